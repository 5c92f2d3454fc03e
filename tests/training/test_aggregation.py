"""Data aggregation (DAgger rounds), merging datasets, re-labelling a model for another alpha."""

import hashlib

import numpy as np
import pytest

from tests.conftest import small_envelope
from tubempc.control.bound import w_err_of
from tubempc.control.lifting import MPCWeights
from tubempc.errors import InvalidInputError
from tubempc.sim.scenarios import (
    EVALUATION_SCENARIOS,
    MATCHED_SCENARIOS,
    OFF_CENTRE_SCENARIOS,
    get_scenario,
)
from tubempc.training.collect import Envelope, near_evaluation, sample_episodes
from tubempc.training.dataset import aggregate, collect_dataset, merge_datasets
from tubempc.training.pipeline import assess_model
from tubempc.training.w_err import estimate_w_err, residual_errors
from tubempc.vehicle import NominalSettings, VehicleParams

CONSTANT_MU = small_envelope()  # the envelope of the `small_dataset` fixture


def test_an_aggregation_round_grows_the_data_deterministically(small_dataset, small_model_file):
    path, model, _ = small_model_file
    base = small_dataset
    a = aggregate(base, path, n_episodes=3, seed=12, workers=1,
                  envelope=CONSTANT_MU, progress=False)
    b = aggregate(base, path, n_episodes=3, seed=12, workers=2,
                  envelope=CONSTANT_MU, progress=False)
    assert a.content_hash == b.content_hash  # same seed, same data, any worker count
    new = a.episode >= base.meta["episodes"]
    # The old rows are kept bit for bit, the new ones follow with renumbered episodes.
    np.testing.assert_array_equal(a.xi[~new], base.xi)
    assert sorted(set(a.episode[new])) == [base.meta["episodes"] + i for i in range(3)]
    assert a.meta["episodes"] == base.meta["episodes"] + 3
    # Each split grows by the new episodes' own split, and the splits stay disjoint.
    splits = {s: set(a.meta["splits"][s]) for s in ("train", "val", "test")}
    for s in splits:
        assert set(base.meta["splits"][s]) <= splits[s]
    assert not (splits["train"] & splits["val"] or splits["train"] & splits["test"]
                or splits["val"] & splits["test"])
    assert sum(len(v) for v in splits.values()) == a.meta["episodes"]
    assert (a.rows("train").astype(int) + a.rows("val") + a.rows("test") == 1).all()
    assert [r["controller"] for r in a.meta["rounds"]] == ["std", "tube-dnn"]
    # The model is recorded by its content, so the data do not depend on where it lies.

    assert a.meta["rounds"][1]["options"]["model_file"] == \
        "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    # A second round on merged data renumbers after all earlier episodes.
    a2 = aggregate(a, path, n_episodes=3, seed=13, workers=1,
                  envelope=CONSTANT_MU, progress=False)
    assert sorted(set(a2.episode[a2.episode >= a.meta["episodes"]])) == \
        [a.meta["episodes"] + i for i in range(3)]
    np.testing.assert_array_equal(a2.xi[:len(a.xi)], a.xi)
    # The new rows come from the Tube-DNN-MPC of the model: they are that controller's plans,
    # which differ from what the Std MPC plans for the same episodes.
    std = collect_dataset(n_episodes=3, seed=12, envelope=CONSTANT_MU, progress=False)
    assert std.xi.shape[1] == a.xi.shape[1]
    assert not np.array_equal(std.plan_u[:50], a.plan_u[new][:50])
    with pytest.raises(InvalidInputError, match="seed"):
        aggregate(a, path, n_episodes=3, seed=12, envelope=CONSTANT_MU, progress=False)


def test_aggregation_rounds_keep_the_evaluation_tasks_out():
    held_out = [get_scenario(s) for s in (*EVALUATION_SCENARIOS, *MATCHED_SCENARIOS,
                                          *OFF_CENTRE_SCENARIOS)]
    # The exclusion covers the off-centre and matched conditions as well as the paper's two ...
    for ev in held_out:
        assert near_evaluation(ev.speed_kmh, ev.mu)
        assert near_evaluation(ev.speed_kmh + 2.9, ev.mu - 0.049)
        assert not near_evaluation(ev.speed_kmh + 3.1, ev.mu)
    # ... and no round's episodes (the seeds the ablation uses) come near any of them.
    for seed in range(1, 4):
        for spec in sample_episodes(Envelope(), 400, seed):
            sc = spec.scenario
            assert not any(abs(sc.speed_kmh - ev.speed_kmh) < 3 and abs(sc.mu - ev.mu) < 0.05
                           for ev in held_out)  # whatever the path kind
    env = Envelope()  # the off-centre conditions lie inside the envelope, at its edges
    assert all(env.mu[0] <= ev.mu <= env.mu[1] and env.speed_kmh[0] <= ev.speed_kmh
               <= env.speed_kmh[1] for ev in held_out)


def test_merging_refuses_other_kinematics(small_dataset):
    rb = collect_dataset(CONSTANT_MU, n_episodes=3, seed=2, progress=False,
                         nominal=NominalSettings(preview_kinematics="paper"))
    with pytest.raises(InvalidInputError, match="nominal"):
        merge_datasets(small_dataset, rb)


def test_relabelling_for_another_alpha_keeps_the_weights_and_matches_the_estimator(
        small_dataset, small_model_file):
    _, model, _ = small_model_file
    relabelled, report = assess_model(model, small_dataset, alpha=0.5)
    xi = small_dataset.xi[:20]
    np.testing.assert_array_equal(relabelled.predict(xi), model.predict(xi))
    bound = w_err_of(relabelled, "relabelled")
    assert bound.provenance["alpha"] == 0.5
    # Independent: the estimator applied by hand to the validation errors at alpha 0.5.
    errors = residual_errors(model, small_dataset, small_dataset.rows("val"), 0.5,
                             MPCWeights().N_p)
    by_hand = estimate_w_err(errors, NominalSettings(), VehicleParams(), {}, "two-track")
    np.testing.assert_allclose(bound.w_bar["q90"], by_hand.w_bar["q90"], rtol=1e-12)
    np.testing.assert_allclose(relabelled.info.w_err, by_hand.w_bar["q90"], rtol=1e-12)
    # The filter changes the error the tube must cover: not the same bound as at alpha 0.9.
    assert not np.allclose(bound.w_bar["q90"], w_err_of(model, "model").w_bar["q90"])
