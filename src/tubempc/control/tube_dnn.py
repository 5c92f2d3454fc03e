"""The Tube-DNN-MPC (Sec. III-IV, last column of Tables III-IV): the Tube-MPC with the learned
residual sequence in the prediction (Eq. 10, the affine term B_w W_f of Eq. 15-19b) and the tube
sized by the network's remaining error W_err instead of W_phys.

Per step: features along the previous plan shifted to now (`learning.residual.horizon_features`),
one batched float32 forward of the network for the whole horizon, the filter of Eq. 9 across
control steps (`filter_horizon`), all three in one compiled call
(`residual_sequence_kernel`), then the tightened QP with W_f fixed. Beyond the paper,
`plan = "learned"` (`tube-dnn-ltv`) plans with the learned model instead: rolled out, linearised
and one LTV QP per step (`plan_learned`; docs/method.md, "The learned plan").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from tubempc.control.bound import w_err_of, w_err_rollout_of
from tubempc.control.condensed import MPCSolution
from tubempc.control.constraint_rows import QPBounds
from tubempc.control.interface import Command, Fallback, Observation, refuse_fixed
from tubempc.control.ltv import linearisation, solve_ltv
from tubempc.control.mpc import SpeedPoint, check_observation
from tubempc.control.qp import QPStatus
from tubempc.control.tube_mpc import TubeMPC, TubeMPCConfig
from tubempc.errors import InvalidInputError, check_path, require
from tubempc.learning.inference import ResidualModel
from tubempc.learning.lowpass import DEFAULT_ALPHA, check_alpha
from tubempc.learning.model_file import check_compatible, load_model
from tubempc.learning.residual import (
    ActuatorPreview,
    filter_horizon,
    horizon_features,
    learned_rollout,
    residual_sequence_kernel,
)
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import VehicleParams

DEFAULT_MODEL = "residual_model.safetensors"  # in the package data
_EMPTY_ROWS = np.zeros((0, 4))  # the kernel's "no plan" (with _NO_PLAN_U), "filter at rest"
_NO_PLAN_U = np.zeros(0)
PLANS = ("offset", "learned")


@dataclass(frozen=True, kw_only=True)
class TubeDNNConfig(TubeMPCConfig):
    """`TubeMPCConfig` with the residual model; `bound` is the model's W_err."""

    model: ResidualModel
    alpha: float  # [-] Eq. (9); must be the one W_err was estimated with
    # Beyond the paper: the steady-state references of the cost (`MPCConfig.feedforward`), the
    # default since round 3 of the design rule (docs/method.md, "The learned plan") chose it
    feedforward: bool = True
    # The global box of W_err cut to fit (`fit_share`, as the Tube-MPC's): the default since
    # the rule of docs/method.md ("A tube that follows the plan and fits", round 2) chose it
    # over the boxes by utilisation (`operating_point = True`, the default before).
    operating_point: bool = False
    # The global box of W_err calibrated jointly over the four components: the default since
    # round 6 of the design rule (docs/method.md, "Round 6, the jointly calibrated global box")
    joint_box: bool = True
    # Beyond the paper (off by default; docs/method.md): re-evaluate the network along each new
    # plan and re-solve, up to `iterations` solves per step, until the planned inputs move less
    # than `tolerance` [rad]. (Planning with the network's Jacobian is `plan = "learned"`.)
    iterations: int = 1
    tolerance: float = 1e-4
    # Beyond the paper (docs/method.md, "The learned plan"): "offset", the paper's residual
    # W_f along the shifted previous plan, fixed in the nominal QP; or "learned", the nominal
    # model plus the network rolled out from the measurement under the shifted previous
    # plan's inputs, linearised about that rollout (the network's exact Jacobian) and one
    # condensed LTV QP on it (real-time iteration); `bound` is then the W_err of that rollout
    plan: str = "offset"
    cg_weight: float = 0.0  # [-] with the learned plan: weight on the CG's lateral error
    # (e_y - L_pre e_phi - L_pre^2 rho / 2)^2 at x_1..x_{N_p}, L_pre = t_pre v_x (`solve_ltv`),
    # beside the paper's cost

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.plan in PLANS, "plan", f"must be one of {', '.join(PLANS)}, got "
                f"{self.plan!r}")
        if self.plan == "learned":
            require(self.solver == "daqp", "solver", "the learned plan (an LTV QP) is solved "
                    "with daqp only")
            require(self.model.info.config.features == "paper", "model_file",
                    "the learned plan takes the paper's features only (with the actual angle "
                    "as a feature, dw/du runs through the actuator, not modelled here)")
            require(self.nominal_state == "measured", "nominal_state",
                    "the learned plan plans from the measurement only")
        require(isinstance(self.cg_weight, int | float) and not isinstance(self.cg_weight, bool)
                and math.isfinite(self.cg_weight) and self.cg_weight >= 0.0, "cg_weight",
                f"must be a finite non-negative number, got {self.cg_weight!r}")
        require(self.cg_weight == 0.0 or self.plan == "learned", "cg_weight",
                "weighs the CG in the learned plan's QP only (plan = 'learned')")
        require(isinstance(self.iterations, int) and not isinstance(self.iterations, bool)
                and self.iterations >= 1, "iterations",
                f"must be a positive integer, got {self.iterations!r}")
        require(isinstance(self.tolerance, int | float) and math.isfinite(self.tolerance)
                and self.tolerance > 0, "tolerance",
                f"must be a finite positive number, got {self.tolerance!r}")
        require(self.iterations == 1 or self.nominal_state == "measured", "nominal_state",
                "the consistent residual (iterations > 1) plans from the measurement only")
        check_alpha(self.alpha)
        check_compatible(self.model.info, self.nominal, self.params)
        trained_alpha = self.bound.provenance.get("alpha")
        require(trained_alpha is None or math.isclose(float(trained_alpha), self.alpha), "alpha",
                f"the model's W_err was estimated with alpha = {trained_alpha}; "
                f"retrain ('tubempc train') for alpha = {self.alpha}")


class TubeDNNMPC(TubeMPC):
    """Tube-DNN-MPC: hybrid prediction with W_f, tube from W_err (Sec. IV)."""

    name = "tube-dnn"

    def __init__(self, config: TubeDNNConfig) -> None:
        super().__init__(config)
        self.config: TubeDNNConfig = config
        self._w_f: np.ndarray | None = None
        self._xi32 = np.empty((config.weights.N_p, config.model.n_features), dtype=np.float32)
        self._layers = config.model.kernel_layers
        weights = self._layers[0]  # the learned plan's: W (out, in) and the activations
        self._weights_out_in = tuple(np.ascontiguousarray(W.T) for W in weights)
        self._hidden = np.empty((len(weights) - 1, config.weights.N_p,
                                 max(W.shape[1] for W in weights)), dtype=np.float32)
        self._mismatch = config.model.info.config.features == "mismatch"

    def measured_on(self) -> dict[str, str]:
        """The plants W_err and the network's training data came from."""
        return {**super().measured_on(),
                self.config.bound.source.removesuffix(" (W_err)"): self.config.model.info.plant}

    def reset(self) -> None:
        """Forget the plan and put the filter at rest."""
        super().reset()
        self._w_f = None

    def residual_sequence(self, obs: Observation) -> np.ndarray | None:
        """W_f(k) (N_p, 4): the filtered network residual along the shifted previous plan;
        None if the network's output is not finite (NaN or inf: a fault), and then the filter
        is put at rest."""
        check_observation(obs, self.horizon)
        plan = self._plan
        x = np.asarray(obs.x, dtype=np.float64)
        u_prev, v_x, mu = float(obs.u_prev), float(obs.v_x), float(obs.mu)
        act = self.actuator_preview(obs)
        w_f = residual_sequence_kernel(  # = the plain composition (tested)
            x, _EMPTY_ROWS if plan is None else plan.x_pred, _NO_PLAN_U if plan is None
            else plan.u, self._plan_age + 1, u_prev, v_x, mu,
            _EMPTY_ROWS if self._w_f is None else self._w_f, self.config.alpha, *self._layers,
            self._xi32, *((0.0, _NO_PLAN_U, 1.0, 1.0, 1.0) if act is None else
                          (act.delta, act.rho, act.Ts, act.tau, act.rate_max)))
        self._w_f = w_f if np.isfinite(w_f).all() else None
        return self._w_f

    def actuator_preview(self, obs: Observation) -> ActuatorPreview | None:
        """What the `mismatch` features need from the observation (None for the paper's);
        a non-finite angle or curvature, or a preview of the wrong length, is refused."""
        if not self._mismatch:
            return None
        delta, rho = float(obs.delta), np.asarray(obs.rho, dtype=np.float64)
        if not (math.isfinite(delta) and rho.shape == (self.horizon,)
                and np.isfinite(rho).all()):
            raise InvalidInputError(f"observation: delta and rho ({self.horizon},) must be "
                                    f"finite, got delta={obs.delta!r}")
        p = self.config.params
        return ActuatorPreview(delta, rho, self.config.nominal.Ts, p.steer_tau,
                               p.delta_rate_max)

    def step(self, obs: Observation) -> Command:
        """One Tube-DNN-MPC step: the paper's (the residual along the shifted plan, one solve),
        or with `iterations` > 1 the consistent residual. A non-finite network output poses
        no QP: the step falls back (`fall_back`, status FAILED). With `plan = "learned"`,
        `plan_learned`."""
        if self.config.plan == "learned":
            return self.plan_learned(obs)
        if self.config.iterations == 1:  # the paper's step
            w_f = self.residual_sequence(obs)
            if w_f is None:
                point = self.point_for(obs)
                return self.fall_back(obs, point, MPCSolution.unsolved(point.qp.layout))
            return self.solve_tube(obs, w_f)
        return self.iterate(obs)

    def iterate(self, obs: Observation) -> Command:
        """Up to `iterations` solves: the network re-evaluated along each new plan (features
        from the shifted previous plan first), the filter from the same W_f(k-1), until the
        planned inputs move less than `tolerance`; the last solved iterate is applied (a
        non-finite network output ends the iterations as a failed solve does)."""
        check_observation(obs, self.horizon)
        cfg = self.config
        point = self.point_for(obs)
        bounds = self.bounds(obs, point)
        previous, plan, age = self._w_f, self._plan, self._plan_age + 1
        ref_x = None if plan is None else plan.x_pred
        ref_u = None if plan is None else plan.u
        sol = None
        for _ in range(cfg.iterations):
            xi = horizon_features(obs.x, ref_x, ref_u, age, obs.u_prev, obs.v_x, obs.mu,
                                  cfg.weights.N_p, self.actuator_preview(obs))
            w_f = filter_horizon(previous, cfg.model.predict32(xi), cfg.alpha)
            healthy = bool(np.isfinite(w_f).all())  # the network's output: no NaN or inf
            new = (self.solve_with(point, obs, xi, w_f, bounds) if healthy
                   else MPCSolution.unsolved(point.qp.layout))
            if new.status != QPStatus.SOLVED:
                break  # keep the last solved iterate (or fall back if there is none)
            moved = math.inf if sol is None else float(np.abs(new.u - sol.u).max())
            sol, self._w_f = new, w_f
            if moved < cfg.tolerance:
                break
            ref_x, ref_u, age = new.x_pred, new.u, 0  # features along the new plan
        if sol is None:
            self._w_f = w_f if healthy else None  # a faulty output: the filter restarts
            return self.fall_back(obs, point, new)
        return self.solve_or_fall_back(sol, obs, math.nan, Fallback.FEEDBACK, None,
                                       bounds.floored)

    def solve_with(self, point: SpeedPoint, obs: Observation, xi: np.ndarray,
                   w_f: np.ndarray, bounds: QPBounds) -> MPCSolution:
        """The tightened QP with the residual sequence w_f fixed (the affine term of Eq. 15)."""
        return point.qp.solve(obs.x, obs.u_prev, w_f, obs.rho, bounds, self.config.solver)

    def plan_learned(self, obs: Observation) -> Command:
        """The learned plan: up to `iterations` times, the model (nominal plus network, the
        Eq. 9 filter if alpha > 0) rolled out from x_k under the inputs (the shifted previous
        plan, its last input held, or u_prev held without one; then each new plan's),
        linearised about that rollout, x_{i+1} ~ A_i x_i + B_i u_i + c_i with
        A_i = A_d + dw/dx, B_i = B_d + dw/du and c_i making the rollout exact, and the
        tightened LTV QP solved on it, until the planned inputs move less than `tolerance`.
        A non-finite rollout or a failed solve ends the iterations; without a solved one the
        step falls back."""
        check_observation(obs, self.horizon)
        cfg = self.config
        N_p = cfg.weights.N_p
        point = self.point_for(obs)
        bounds = self.bounds(obs, point)
        Lf = point.qp.lifted
        A_d, B_d, E_d = Lf.Acal[:N_X], Lf.Bcal[:N_X, :1], Lf.Ecal[:N_X, :1]
        x = np.asarray(obs.x, dtype=np.float64)
        rho = np.asarray(obs.rho, dtype=np.float64)
        u = self._shifted_inputs(float(obs.u_prev))
        previous = _EMPTY_ROWS if self._w_f is None else self._w_f
        sol, new = None, MPCSolution.unsolved(point.qp.layout)
        for _ in range(cfg.iterations):
            X, w, J = learned_rollout(x, u, rho, A_d, B_d, E_d, float(obs.v_x), float(obs.mu),
                                      previous, cfg.alpha, *self._layers,
                                      self._weights_out_in, self._hidden)
            if not (np.isfinite(X).all() and np.isfinite(J).all()):  # an overflowing network
                new = MPCSolution.unsolved(point.qp.layout)
                break
            A_seq, B_seq, c_seq = linearisation(A_d, B_d, X, u, J)
            new = solve_ltv(point.qp, A_seq, B_seq, c_seq, x, float(obs.u_prev), bounds, rho,
                            cfg.cg_weight, self.nominal.t_pre * float(obs.v_x))
            if new.status != QPStatus.SOLVED:
                break
            moved = math.inf if sol is None else float(np.abs(new.u - sol.u).max())
            sol, self._w_f = new, w
            if moved < cfg.tolerance:
                break
            u = _held(new.u, N_p)
        if sol is None:
            self._w_f = None
            return self.fall_back(obs, point, new)
        return self.solve_or_fall_back(sol, obs, math.nan, Fallback.FEEDBACK, None,
                                       bounds.floored)

    def _shifted_inputs(self, u_prev: float) -> np.ndarray:
        """u_0..u_{N_p-1} [rad] of the previous plan shifted to now (its last input held), or
        u_prev held without one."""
        N_p, plan = self.config.weights.N_p, self._plan
        if plan is None:
            return np.full(N_p, u_prev)
        return _held(plan.u[self._plan_age + 1:], N_p, plan.u[-1])


def _held(u: np.ndarray, n: int, last: float | None = None) -> np.ndarray:
    """u (k,) extended (or cut) to n entries by holding its last one (or `last` if u is
    empty)."""
    out = np.empty(n)
    k = min(u.size, n)
    out[:k] = u[:k]
    out[k:] = u[k - 1] if k else last
    return out


def default_model_path() -> Path:
    """The model shipped in the package data (made by the full pipeline)."""
    return Path(str(resources.files("tubempc") / "data" / DEFAULT_MODEL))


def make_tube_dnn(model_file: str | Path | None = None, alpha: float | None = None,
                  **options: object) -> TubeDNNMPC:
    """Factory for the registry: the model from `model_file` (default: the packaged one);
    `alpha` defaults to the one its W_err was estimated with; other options are
    `TubeDNNConfig` fields."""
    return TubeDNNMPC(_config(model_file, alpha, options))


def make_tube_dnn_ltv(model_file: str | Path | None = None, alpha: float | None = None,
                      **options: object) -> TubeDNNMPC:
    """Factory for the registry: `make_tube_dnn` with the learned plan (`plan = "learned"`)
    and its W_err."""
    refuse_fixed(options, "plan")
    return TubeDNNMPC(_config(model_file, alpha, {**options, "plan": "learned"}))


def _config(model_file: str | Path | None, alpha: float | None,
            options: dict[str, object]) -> TubeDNNConfig:
    refuse_fixed(options, "model_file", "model", "bound")
    path = (default_model_path() if model_file is None
            else Path(check_path(model_file, "model_file")))
    # The settings the model must match (unknown option names are refused by from_options).
    nominal = options.get("nominal", NominalSettings())
    params = options.get("params", VehicleParams())
    require(isinstance(nominal, NominalSettings), "nominal",
            f"must be a NominalSettings, got {type(nominal).__name__}")
    require(isinstance(params, VehicleParams), "params",
            f"must be a VehicleParams, got {type(params).__name__}")
    assert isinstance(nominal, NominalSettings) and isinstance(params, VehicleParams)
    model = load_model(path, nominal, params)
    source = f"model file {str(path)!r}"
    learned = options.get("plan") == "learned"
    require(not learned or model.info.config.features == "paper", "model_file",
            "the learned plan takes the paper's features only (with the actual angle as a "
            "feature, dw/du runs through the actuator, not modelled here)")
    bound = w_err_rollout_of(model, source) if learned else w_err_of(model, source)
    if alpha is None:
        alpha = float(bound.provenance.get("alpha", DEFAULT_ALPHA))
    return TubeDNNConfig.from_options(model=model, bound=bound, alpha=alpha, **options)


BEYOND_THE_PAPER = ("iterations", "tolerance", "feedforward", "nominal_state",
                    "mu_margin_sigmas", "operating_point", "friction_bands", "follow_plan",
                    "fit_share", "fit_cap_first", "plan", "cg_weight", "joint_box")


class PaperTubeDNNMPC(TubeDNNMPC):
    """The paper's Tube-DNN-MPC by name, whatever `tube-dnn`'s defaults become."""

    name = "tube-dnn-paper"


def make_tube_dnn_paper(model_file: str | Path | None = None, alpha: float | None = None,
                        **options: object) -> PaperTubeDNNMPC:
    """`make_tube_dnn` with the paper's structure pinned: one solve with the residual fixed,
    no feedforward, the global box per component and uncut; the options of `BEYOND_THE_PAPER`
    and a model of other features are refused by name. It predicts with the nominal model and
    horizon its model file was trained for (the package's: rigid-body kinematics over 20 steps
    since round 5; a model trained on Eq. 2a as printed, with `nominal`, gives the paper's)."""
    for name in BEYOND_THE_PAPER:
        require(name not in options, name, "is not an option of the paper's Tube-DNN-MPC "
                "(use 'tube-dnn')")
    config = _config(model_file, alpha, {**options, "iterations": 1, "feedforward": False,
                                         "operating_point": False, "fit_share": None,
                                         "joint_box": False})
    require(config.model.info.config.features == "paper", "model_file",
            "the paper's Tube-DNN-MPC takes a model of the paper's features (Eq. 7)")
    return PaperTubeDNNMPC(config)
