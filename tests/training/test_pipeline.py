"""Dataset file, horizon features, the filter across control steps, W_err from validation data."""

import numpy as np
import pytest

from tubempc.control.bound import w_err_of
from tubempc.control.lifting import MPCWeights
from tubempc.errors import InvalidInputError
from tubempc.learning.features import Feature
from tubempc.learning.residual import filter_horizon, horizon_features
from tubempc.training.dataset import collect_dataset, load_dataset, save_dataset, split_episodes
from tubempc.training.w_err import residual_errors
from tubempc.vehicle import NominalSettings, VehicleParams

N_P = MPCWeights().N_p  # [-] the collection's plans and W_err's horizon

NOMINAL, PARAMS = NominalSettings(), VehicleParams()


def test_same_seed_same_dataset_hash_at_one_and_two_workers():
    one = collect_dataset(n_episodes=3, seed=4, workers=1, progress=False)
    two = collect_dataset(n_episodes=3, seed=4, workers=2, progress=False)
    assert one.content_hash == two.content_hash
    assert one.content_hash != collect_dataset(n_episodes=3, seed=5, progress=False).content_hash


def test_dataset_rows_and_splits(small_dataset):
    ds = small_dataset
    n = len(ds.xi)
    assert ds.w.shape == (n, 4) and ds.plan_x.shape == (n, N_P + 1, 4)
    assert ds.plan_u.shape == (n, N_P)
    masks = [ds.rows(s) for s in ("train", "val", "test")]
    assert (sum(m.astype(int) for m in masks) == 1).all()  # every row in exactly one split
    for m in masks:  # splits are by episode
        for other in masks:
            if other is not m:
                assert not set(ds.episode[m]) & set(ds.episode[other])
    assert split_episodes(100, 3) == split_episodes(100, 3)
    assert [len(v) for v in split_episodes(100, 3).values()] == [80, 10, 10]
    # The commanded steering is a feature, mu is the episode's.
    assert np.isin(ds.xi[:, Feature.MU], [ds.xi[ds.episode == e, Feature.MU][0]
                                          for e in np.unique(ds.episode)]).all()


def test_dataset_file_round_trip_and_refusals(small_dataset, tmp_path):
    path = tmp_path / "d.npz"
    save_dataset(small_dataset, path)
    back = load_dataset(path, NOMINAL, PARAMS)
    np.testing.assert_array_equal(back.xi, small_dataset.xi)
    assert back.content_hash == small_dataset.content_hash
    with pytest.raises(InvalidInputError, match="no such file"):
        load_dataset(tmp_path / "missing.npz", NOMINAL, PARAMS)
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(InvalidInputError, match="not a readable dataset"):
        load_dataset(tmp_path / "cut.npz", NOMINAL, PARAMS)
    from tubempc.training.dataset import ARRAYS

    altered = {k: getattr(small_dataset, k) for k in ARRAYS}
    altered["w"] = altered["w"] * 1.01
    import json
    np.savez_compressed(tmp_path / "alt.npz", **altered,
                        meta=np.array(json.dumps(small_dataset.meta)))
    with pytest.raises(InvalidInputError, match="content hash mismatch"):
        load_dataset(tmp_path / "alt.npz", NOMINAL, PARAMS)
    # a file of the previous format (no actual steering angle) is refused with the reason
    old = {k: altered[k] for k in ARRAYS if k not in ("delta", "rho_next")}
    np.savez_compressed(tmp_path / "old.npz", **old, meta=np.array(json.dumps(
        dict(small_dataset.meta, format="tubempc-dataset-1"))))
    with pytest.raises(InvalidInputError, match="old.npz.*actual steering angle: collect again"):
        load_dataset(tmp_path / "old.npz", NOMINAL, PARAMS)
    with pytest.raises(InvalidInputError, match="t_pre"):
        load_dataset(path, NominalSettings(t_pre=0.3), PARAMS)


def test_horizon_features_follow_the_shifted_plan():
    plan_x = np.arange(44, dtype=float).reshape(11, 4)
    plan_u = np.arange(10, dtype=float) / 100
    x = np.array([9.0, 8.0, 7.0, 6.0])
    xi = horizon_features(x, plan_x, plan_u, 2, 0.5, 20.0, 0.3, 10)
    np.testing.assert_array_equal(xi[0, :4], x)  # slot 0: the measurement
    np.testing.assert_array_equal(xi[1:, :4], plan_x[[3, 4, 5, 6, 7, 8, 9, 10, 10]])
    np.testing.assert_array_equal(xi[:, Feature.DELTA_F], plan_u[[2, 3, 4, 5, 6, 7, 8, 9, 9, 9]])
    assert (xi[:, Feature.V_X] == 20.0).all() and (xi[:, Feature.MU] == 0.3).all()
    held = horizon_features(x, None, None, 1, 0.5, 20.0, 0.3, 10)
    assert (held[:, :4] == x).all() and (held[:, Feature.DELTA_F] == 0.5).all()


def test_filter_matches_the_closed_form_step_response():
    """Constant predictions c from rest: every slot is (1 - alpha^(k+1)) c (Eq. 9)."""
    c = np.tile([1.0, -2.0, 0.5, 3.0], (10, 1))
    W = None
    for k in range(30):
        W = filter_horizon(W, c, 0.9)
        np.testing.assert_allclose(W, (1 - 0.9 ** (k + 1)) * c, rtol=1e-12)


def test_filter_averages_the_predictions_of_each_instant():
    """Independent check: with predictions p(k)[i] = f(k + i) + g(k) of the residual at time
    k + i, slot i of W_f(k) is the exponential average over the steps j <= k that predicted
    time t = k + i (the entering slot inheriting from its neighbour), by explicit sums."""
    alpha, N, K = 0.8, 5, 12
    rng = np.random.default_rng(0)
    f, g = rng.normal(size=K + N), rng.normal(size=K)
    preds = [np.array([[f[k + i] + g[k]] * 4 for i in range(N)]) for k in range(K)]
    W = None
    for k in range(K):
        W = filter_horizon(W, preds[k], alpha)
    # Estimate of time t after step k: its slot at step j is t - j; slots beyond N-1 were
    # not predicted yet and inherit the value of slot N-1 (time j + N - 1) at that step.
    def estimate(t: int, k: int) -> float:
        if k < 0:
            return 0.0
        slot = t - k
        if slot > N - 1:
            return estimate(t - 1, k)
        return alpha * estimate(t, k - 1) + (1 - alpha) * preds[k][slot, 0]

    for i in range(N):
        assert W[i, 0] == pytest.approx(estimate(K - 1 + i, K - 1), rel=1e-12)


def test_w_err_comes_from_validation_episodes_only(small_model_file, small_dataset):
    _, model, report = small_model_file
    ds = small_dataset
    val = ds.rows("val")
    errors = residual_errors(model, ds, val, 0.9, N_P)
    # One row per validation step whose horizon fits in its episode; the max is the max.
    n_val_eps = len(np.unique(ds.episode[val]))
    assert len(errors) == int(val.sum()) - (N_P - 1) * n_val_eps
    np.testing.assert_array_equal(report.w_err.w_bar["max"], np.abs(errors).max(axis=0))
    # Changing every non-validation row leaves the estimate unchanged.
    from dataclasses import replace
    other = replace(ds, w=np.where(val[:, None], ds.w, 10.0 * ds.w))
    np.testing.assert_array_equal(residual_errors(model, other, val, 0.9, N_P), errors)
    assert w_err_of(model, "m").rows == N_P
    assert report.samples["val"] == int(val.sum())


def test_errors_follow_the_latest_solved_plan_across_fallbacks(small_model_file, small_dataset):
    """A step whose recorded plan is NaN (a fallback) neither crashes the estimate nor is
    used: its features come from the previous solved plan, two steps old."""
    from dataclasses import replace

    _, model, _ = small_model_file
    ds = small_dataset
    val = ds.rows("val")
    first = np.flatnonzero(val)[0]
    plan_x = ds.plan_x.copy()
    plan_x[first + 5, 3:] = np.nan  # a shifted-plan fallback at step 5
    errors = residual_errors(model, replace(ds, plan_x=plan_x), val, 0.9, N_P)
    assert np.isfinite(errors).all()
    clean = residual_errors(model, ds, val, 0.9, N_P)
    np.testing.assert_array_equal(errors[:6], clean[:6])  # steps 0..5 do not see it
    assert not np.array_equal(errors[6], clean[6])  # step 6 uses the plan of step 4


def test_network_beats_zero_predictor_on_held_out_steps(small_model_file):
    _, _, report = small_model_file
    for split in ("val", "test"):
        net, zero = report.rmse[split]["network"], report.rmse[split]["zero"]
        # e_y and e_phi: what the rigid-body nominal model still misses (the tyres' and the
        # actuator's) is partly learnable from the small data set (val 0.70 / 0.63 of zero)
        assert net[0] < zero[0] and net[1] < zero[1]


def test_a_dataset_whose_controller_fell_back_loads_and_an_inf_plan_is_refused(small_dataset,
                                                                                tmp_path):
    """A step that fell back to the shifted plan records NaN where the plan ran out (the
    collection on 30-120 km/h met one): such a file loads; an inf in a plan is refused."""
    import json

    from tubempc.training.dataset import ARRAYS, _hash_arrays

    for value, ok in ((np.nan, True), (np.inf, False)):
        arrays = {k: np.array(getattr(small_dataset, k)) for k in ARRAYS}
        arrays["plan_x"][5, -1] = value
        arrays["plan_u"][5, -1] = value
        meta = dict(small_dataset.meta, content_hash=_hash_arrays(arrays))
        path = tmp_path / f"fell-back-{ok}.npz"
        np.savez_compressed(path, **arrays, meta=np.array(json.dumps(meta)))
        if ok:
            assert np.isnan(load_dataset(path, NOMINAL, PARAMS).plan_x[5, -1]).all()
        else:
            with pytest.raises(InvalidInputError, match="plan_x"):
                load_dataset(path, NOMINAL, PARAMS)


def test_rollout_errors_start_at_the_networks_one_step_error(small_model_file, small_dataset):
    """The learned plan's error e_1 from each step is the recorded one-step mismatch less the
    network's prediction there (the dataset's w, not the rollout code), e_i grows by the
    increments d_i = e_{i+1} - A_d e_i, and the learned plan's W_err in the model file is
    their q90 jointly over the components on the validation episodes."""
    from tubempc.control.bound import joint_statistic, w_err_rollout_of
    from tubempc.training.w_err import rollout_errors
    from tubempc.vehicle.speed_grid import SPEED_GRID, grid_speed

    _, model, _ = small_model_file
    ds, val = small_dataset, small_dataset.rows("val")
    e, d, steps = rollout_errors(model, ds, val, NOMINAL, PARAMS, N_P)
    rows = [k for ep in np.unique(ds.episode[val])
            for k in np.flatnonzero(ds.episode == ep)[:-N_P]]
    assert e.shape == d.shape == (len(rows), N_P, 4)
    np.testing.assert_array_equal(steps, rows)
    np.testing.assert_allclose(e[:, 0], ds.w[rows] - model.predict(ds.xi[rows]), atol=1e-6)
    np.testing.assert_allclose(d[:, 0], e[:, 0])
    A = NOMINAL.model(grid_speed(float(ds.xi[rows[3], Feature.V_X]), SPEED_GRID), PARAMS).A_d
    np.testing.assert_allclose(d[3, 1:], e[3, 1:] - e[3, :-1] @ A.T, atol=1e-12)
    bound = w_err_rollout_of(model, "m")
    np.testing.assert_allclose(bound.w_bar["q90"], joint_statistic(np.abs(d), "q90"))
    assert bound.provenance["alpha"] == 0.0


def test_a_dagger_round_relabels_the_learned_plans_bound_only(small_model_file, tmp_path):
    """`dagger_learned_plan`: episodes with the learned plan in the loop, its W_err measured on
    them; the weights and the offset's W_err are the file's."""
    from tubempc.control import make_controller
    from tubempc.control.bound import w_err_rollout_of
    from tubempc.learning.model_file import save_model
    from tubempc.training.pipeline import dagger_learned_plan

    path, model, _ = small_model_file
    labelled = dagger_learned_plan(path, 2, 5, progress=False)
    assert "DAgger" in w_err_rollout_of(labelled, "m").provenance["what"]
    assert not np.array_equal(w_err_rollout_of(labelled, "m").w_bar["q90"],
                              w_err_rollout_of(model, "m").w_bar["q90"])
    for k, v in w_err_of(model, "m").w_bar.items():
        np.testing.assert_array_equal(w_err_of(labelled, "m").w_bar[k], v)
    for (W, b), (W2, b2) in zip(labelled.layers, model.layers, strict=True):
        np.testing.assert_array_equal(W, W2)
        np.testing.assert_array_equal(b, b2)
    out = tmp_path / "labelled.safetensors"
    save_model(out, labelled)
    ctrl = make_controller("tube-dnn-ltv", model_file=out)
    np.testing.assert_array_equal(ctrl.config.bound.w_bar["q90"],
                                  w_err_rollout_of(labelled, "m").w_bar["q90"])
