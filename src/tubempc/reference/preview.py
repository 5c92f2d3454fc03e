"""Preview-point tracking errors (Sec. II-A, Eq. 2) from the plant's pose and the path.

The preview point lies L_pre = t_pre v_x ahead of the CG along the vehicle heading; its lateral
offset e_y,p, heading error e_phi,p and the path curvature rho at its projection are what the
tracking state x = [e_y,p, e_phi,p, v_y, r] and the curvature disturbance of Eq. (2b) use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tubempc.errors import require
from tubempc.reference.paths import Path


@dataclass(frozen=True)
class TrackingErrors:
    """Errors of the preview point and of the CG with respect to the path."""

    e_y: float  # [m] signed lateral offset of the preview point (positive = left), e_y,p
    e_phi: float  # [rad] vehicle heading minus path heading at its projection, in (-pi, pi]
    rho: float  # [1/m] path curvature at the preview point's projection, Eq. (2b)
    s_preview: float  # [m] arc length of the preview point's projection
    e_y_cg: float  # [m] signed lateral offset of the CG
    e_phi_cg: float  # [rad] vehicle heading minus path heading at the CG's projection
    s_cg: float  # [m] arc length of the CG's projection


def _wrap_to_pi(angle: float) -> float:
    """`angle` [rad] wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def tracking_errors(X: float, Y: float, psi: float, v_x: float, path: Path, t_pre: float,
                    s_hint: float | None = None) -> TrackingErrors:
    """Tracking errors of the pose (X, Y [m], psi [rad]) at speed v_x [m/s] and preview t_pre [s].

    The preview point is P = (X + L_pre cos psi, Y + L_pre sin psi), L_pre = t_pre v_x.
    `s_hint` [m] is a guess of the CG's arc length (e.g. the last step's `s_cg`); the preview
    point is searched around s_cg + L_pre.
    """
    require(math.isfinite(X), "X", "must be finite")
    require(math.isfinite(Y), "Y", "must be finite")
    require(math.isfinite(psi), "psi", "must be finite")
    require(math.isfinite(v_x) and v_x >= 0.0, "v_x", "must be finite and >= 0")
    require(math.isfinite(t_pre) and t_pre >= 0.0, "t_pre", "must be finite and >= 0")
    L_pre = t_pre * v_x  # [m]
    s_cg, e_y_cg = path.project((X, Y), s_hint)
    c, sn = math.cos(psi), math.sin(psi)
    s_p, e_y = path.project((X + L_pre * c, Y + L_pre * sn), s_cg + L_pre)
    return TrackingErrors(
        e_y=e_y,
        e_phi=_wrap_to_pi(psi - float(path.heading(s_p))),
        rho=float(path.curvature(s_p)),
        s_preview=s_p,
        e_y_cg=e_y_cg,
        e_phi_cg=_wrap_to_pi(psi - float(path.heading(s_cg))),
        s_cg=s_cg,
    )


def curvature_preview(path: Path, s_preview: float, v_x: float, Ts: float, N: int) -> np.ndarray:
    """Path curvature [1/m] `(N,)` at s_preview + v_x Ts i, i = 0..N-1 (the MPC horizon)."""
    require(math.isfinite(s_preview), "s_preview", f"must be finite, got {s_preview}")
    require(math.isfinite(v_x) and v_x >= 0.0, "v_x", f"must be finite and >= 0, got {v_x}")
    require(math.isfinite(Ts) and Ts > 0.0, "Ts", f"must be finite and > 0, got {Ts}")
    require(isinstance(N, int | np.integer) and not isinstance(N, bool) and N >= 1, "N",
            f"must be an integer >= 1, got {N!r}")
    return np.asarray(path.curvature(s_preview + v_x * Ts * np.arange(N)), dtype=float)
