"""Dataset file, horizon features, the filter across control steps, W_err from validation data."""

import numpy as np
import pytest

from tubempc.errors import InvalidInputError
from tubempc.learning.dataset import collect_dataset, load_dataset, save_dataset, split_episodes
from tubempc.learning.features import Feature
from tubempc.learning.pipeline import w_err_of
from tubempc.learning.residual import (
    estimate_w_err,
    filter_horizon,
    horizon_features,
    residual_errors,
)
from tubempc.vehicle import NominalSettings, VehicleParams

NOMINAL, PARAMS = NominalSettings(), VehicleParams()


def test_same_seed_same_dataset_hash_at_one_and_two_workers():
    one = collect_dataset(n_episodes=3, seed=4, workers=1, progress=False)
    two = collect_dataset(n_episodes=3, seed=4, workers=2, progress=False)
    assert one.content_hash == two.content_hash
    assert one.content_hash != collect_dataset(n_episodes=3, seed=5, progress=False).content_hash


def test_dataset_rows_and_splits(small_dataset):
    ds = small_dataset
    n = len(ds.xi)
    assert ds.w.shape == (n, 4) and ds.plan_x.shape == (n, 11, 4) and ds.plan_u.shape == (n, 10)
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
    altered = {k: getattr(small_dataset, k) for k in ("xi", "w", "rho", "episode", "plan_x",
                                                       "plan_u")}
    altered["w"] = altered["w"] * 1.01
    import json
    np.savez_compressed(tmp_path / "alt.npz", **altered,
                        meta=np.array(json.dumps(small_dataset.meta)))
    with pytest.raises(InvalidInputError, match="content hash mismatch"):
        load_dataset(tmp_path / "alt.npz", NOMINAL, PARAMS)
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


def test_w_err_comes_from_validation_episodes_only(small_model_file, small_dataset):
    _, model, report = small_model_file
    ds = small_dataset
    val = ds.rows("val")
    errors = residual_errors(model, ds, val, 0.9, 10)
    expected = estimate_w_err(errors, NOMINAL, PARAMS, {})
    for s, w in expected.w_bar.items():
        np.testing.assert_array_equal(report.w_err.w_bar[s], w)
    # Changing every non-validation row leaves the estimate unchanged.
    from dataclasses import replace
    other = replace(ds, w=np.where(val[:, None], ds.w, 10.0 * ds.w))
    np.testing.assert_array_equal(residual_errors(model, other, val, 0.9, 10), errors)
    assert w_err_of(model, "m").rows == 10
    assert report.samples["val"] == int(val.sum())


def test_network_beats_zero_predictor_on_held_out_steps(small_model_file):
    _, _, report = small_model_file
    for split in ("val", "test"):
        net, zero = report.rmse[split]["network"], report.rmse[split]["zero"]
        assert net[0] < 0.5 * zero[0]  # e_y residual: the L_pre r term is learnable
