"""The ablation: its selection rules on synthetic scores, the verdict, and `--quick --ablation`."""

import itertools
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tubempc.control.bound import load_bound, save_bound
from tubempc.errors import InvalidInputError
from tubempc.experiments.ablation import (
    INGREDIENTS,
    STEP_P99_LIMIT_MS,
    TABLE_SCENARIOS,
    Score,
    Variant,
    admissible,
    greedy_combination,
    verdict,
)
from tubempc.experiments.cli import main
from tubempc.experiments.config import AblationConfig, config_from_dict

PAPER = Variant("tube-dnn")
GAIN = {"iterations": 0.4, "linearise": 2.0, "dagger": -1.0, "rigid-body": 3.0,
        "feedforward": 2.5, "alpha": 0.2, "operating-point": -0.5,
        "operating-point-friction": -0.2, "propagated": 0.3,
        "fit": -0.1, "joint": -0.05}  # synthetic RMSE reductions [cm]


def _on(v: Variant) -> set[str]:
    return {i for i in INGREDIENTS if _has(v, i)}


def _has(v: Variant, ingredient: str) -> bool:
    return {"iterations": v.iterations > 1, "linearise": v.linearise, "dagger": v.dagger,
            "rigid-body": v.rigid_body, "feedforward": v.feedforward,
            "alpha": v.alpha is not None,
            "operating-point": v.operating_point and not v.friction_bands,
            "operating-point-friction": v.friction_bands, "propagated": v.propagated,
            "fit": v.fit, "joint": v.joint}[ingredient]


def _score(v: Variant) -> Score:
    on = _on(v)
    rmse = 10.0 - sum(GAIN[i] for i in on)
    if {"rigid-body", "feedforward"} <= on:
        rmse += 2.0  # they overlap: together they earn less than the sum
    p99 = 5.0 if "linearise" in on else 0.5  # linearisation is too slow
    return Score(rmse / 100, 0.10, p99)


def _add(v: Variant, i: str) -> Variant:
    return v.with_ingredient(i, 3, 0.5)


def test_greedy_takes_the_best_admissible_ingredient_until_none_helps():
    best, path = greedy_combination(PAPER, INGREDIENTS, _add, _score, lambda v: 0.2)
    # Brute force over every subset without the (inadmissible) linearisation, for reference.
    subsets = [set(c) for n in range(len(INGREDIENTS) + 1)
               for c in itertools.combinations([i for i in INGREDIENTS if i != "linearise"], n)]

    def variant(s: set[str]) -> Variant:
        v = PAPER
        for i in s:
            v = _add(v, i)
        return v

    subsets = [s for s in subsets if variant(s).compatible  # propagated: not with iterations
               and not {"operating-point", "operating-point-friction"} <= s]  # one box or other

    def rmse(s: set[str]) -> float:
        return _score(variant(s)).rmse_e_y_m

    # Greedy: rigid-body (3.0) first, then feedforward (0.5 net), iterations (0.4, before the
    # propagated state's 0.3, which it then excludes), alpha; dagger, the operating point, the
    # fit and the joint box hurt and linearise is too slow, so they stay out; here greedy finds
    # the optimum.
    assert _on(best) == {"rigid-body", "feedforward", "iterations", "alpha"}
    assert _score(best).rmse_e_y_m == pytest.approx(min(rmse(s) for s in subsets))
    assert [p["variant"] for p in path] == ["tube-dnn-paper", "tube-dnn+rigid-body",
                                            "tube-dnn+rigid-body+feedforward",
                                            "tube-dnn+iterations+rigid-body+feedforward",
                                            "tube-dnn+iterations+rigid-body+feedforward"
                                            "+alpha=0.5"]


def test_greedy_refuses_a_worse_cg_than_the_tube():
    best, path = greedy_combination(PAPER, INGREDIENTS, _add, _score, lambda v: 0.05)
    assert best == PAPER and len(path) == 1  # every candidate's CG (0.10) exceeds 0.05
    assert not admissible(Score(0.01, 0.05, STEP_P99_LIMIT_MS), 0.05)  # p99 bar is strict
    assert admissible(Score(0.01, 0.05, 1.9), 0.05)


def test_variant_names():
    assert PAPER.name == "tube-dnn-paper"
    assert Variant("tube", rigid_body=True).name == "tube+rigid-body"
    v = _add(_add(PAPER, "alpha"), "dagger")
    assert v.name == "tube-dnn+dagger+alpha=0.5"


def _metrics(rmse: float, cg: float, p99: float = 0.5) -> dict[str, float]:
    return {"rmse_e_y_m": rmse, "rmse_e_y_cg_m": cg, "step_time_p99_ms": p99}


def test_verdict_needs_the_paper_reduction_and_a_win_everywhere():
    table = {"tube": {s: _metrics(0.20, 0.15) for s in TABLE_SCENARIOS},
             "tube-dnn-paper": {s: _metrics(0.14, 0.10) for s in TABLE_SCENARIOS},
             "tube-dnn+x": {s: _metrics(0.05, 0.09) for s in TABLE_SCENARIOS}}
    ref = {k: "tube" for k in table}
    v = verdict(table, "tube-dnn+x", ref)
    assert v["bar"]["dlc-80-0.85"]["reduction_pct"] == pytest.approx(75.0)
    assert v["bar_met"] and v["becomes_default"]
    table["tube-dnn+x"]["dlc-115-0.2"] = _metrics(0.05, 0.11)  # worse CG than the paper's
    v = verdict(table, "tube-dnn+x", ref)
    assert v["bar_met"] and not v["wins_vs_paper"]["dlc-115-0.2"] and not v["becomes_default"]
    table["tube-dnn+x"]["dlc-100-0.3"] = _metrics(0.12, 0.09)  # 40 % < 51.7 %
    assert not verdict(table, "tube-dnn+x", ref)["bar_met"]


def test_ablation_config_is_checked_by_name():
    with pytest.raises(InvalidInputError, match="iterations"):
        AblationConfig(iterations=1)
    with pytest.raises(InvalidInputError, match=r"\[ablation\] unknown key 'rounds'"):
        config_from_dict({"ablation": {"rounds": 2}})
    with pytest.raises(InvalidInputError, match="alpha"):
        AblationConfig(alphas=(1.0,))
    with pytest.raises(InvalidInputError, match=r"\[ablation\] alphas: must be a non-empty"):
        config_from_dict({"ablation": {"alphas": 0.5}})
    with pytest.raises(InvalidInputError, match="repeat"):
        AblationConfig(alphas=(0.5, 0.5))
    with pytest.raises(InvalidInputError, match="patience"):
        AblationConfig(patience=True)
    with pytest.raises(InvalidInputError, match="7 tuning scenarios"):
        AblationConfig(tuning_scenarios=8)


@pytest.mark.slow
def test_quick_ablation_end_to_end(quick_reproduction_copy, capsys):
    out = quick_reproduction_copy  # the main run's stages are reused
    assert main(["reproduce", "--quick", "--ablation", "--out", str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    table, notes = doc["ablation"], doc["ablation_notes"]
    assert set(notes["rows"]) == set(table)
    for row in ("tube-dnn-paper", "tube-dnn+iterations", "tube-dnn+linearise",
                "tube-dnn+dagger", "tube-dnn+rigid-body", "tube-dnn+feedforward",
                "tube-dnn+alpha=0.5", "std+rigid-body", "tube+rigid-body", "std+feedforward",
                "tube+feedforward", "tube-dnn+fit", "tube+fit", notes["best"]):
        assert set(table[row]) == set(TABLE_SCENARIOS[:2])  # the quick run's table_scenarios
        for sid, m in table[row].items():
            assert m["scenario"] == sid and m["variant"] == row and m["steps"] > 0
    # The main run's Tube-DNN-MPC and Tube-MPC are the paper's plus their defaults beyond the
    # paper (the tube cut to fit; for tube-dnn the feedforward and the joint box too): same
    # files, same options, same metrics as those rows.
    for sid in table["tube-dnn-paper"]:
        for row, main_name in (("tube-dnn+feedforward+fit+joint", "tube-dnn"),
                               ("tube+fit", "tube")):
            assert table[row][sid]["rmse_e_y_m"] == doc["scenarios"][sid][main_name]["rmse_e_y_m"]
    assert notes["greedy_path"][0]["variant"] == "tube-dnn-paper"
    de = notes["dagger_errors"]
    assert de["rows"]["round1"] > 0 and len(de["dagger_model_on_its_own_states"]) == 4
    report = (out / "report.md").read_text()
    assert "## Ablation" in report and "### `dlc-100-0.3`" in report
    assert "### `dlc-115-0.2`" not in report
    capsys.readouterr()
    # A second run reuses every ablation stage: no new artefact, the same table.
    stages = sorted((out / "stages").iterdir())
    assert main(["reproduce", "--quick", "--ablation", "--out", str(out)]) == 0
    assert sorted((out / "stages").iterdir()) == stages
    again = json.loads((out / "results.json").read_text())
    assert again["ablation"] == table
    # dagger_errors was recomputed on every run (issue 33): now a stage of its own, reused
    assert "ablation-dagger-errors" in again["cached_stages"]
    assert again["ablation_notes"]["dagger_errors"] == de


def test_plant_jacobian_finds_the_term_eq_2a_omits():
    from tubempc.experiments.ablation import plant_residual_jacobian
    from tubempc.vehicle import NominalSettings, VehicleParams

    params = VehicleParams()
    xi = np.array([0.0, 0.0, 0.0, 0.01, 0.005, 25.0, 1.0])  # gentle, linear tyre range
    J = plant_residual_jacobian(xi, NominalSettings(preview_kinematics="paper"))  # Eq. 2a's
    # Independent closed form: the rigid-body kinematics' A_d minus the paper's, whose e_y row
    # carries L_pre r (and L_pre v_y Ts-scaled) terms; the plant shows the same slopes.
    diff = (NominalSettings(preview_kinematics="rigid-body").model(25.0, params).A_d
            - NominalSettings(preview_kinematics="paper").model(25.0, params).A_d)
    np.testing.assert_allclose(J[0, 2:4], diff[0, 2:4], rtol=0.1)
    # A shift along e_y changes nothing on a straight road: no residual slope at all.
    np.testing.assert_allclose(J[:, 0], 0.0, atol=1e-8)


@pytest.mark.slow
def test_every_ablation_artefact_comes_from_the_reproductions_plant(tmp_path):
    """On another plant (a third party's, as module:factory) the ablation's own collection, its
    W_phys, its DAgger round and its closed loops all run on that plant: each file names it,
    and `simulate` (which refuses a file measured on another plant) runs the Tube-MPC and the
    DAgger Tube-DNN-MPC built on them there."""
    from tubempc.experiments.ablation import (
        Inputs,
        Variant,
        base_data,
        metrics_of,
        model_and_data,
        w_phys_file,
    )
    from tubempc.experiments.config import quick_config
    from tubempc.learning.config import TrainingConfig
    from tubempc.learning.model_file import save_model
    from tubempc.training.collect import Envelope, PlantSpec, measure_w_phys
    from tubempc.training.dataset import collect_dataset, load_dataset, save_dataset
    from tubempc.training.pipeline import train_model
    from tubempc.vehicle import NominalSettings, VehicleParams

    plant, name = PlantSpec("tests.sim.stub_plant:make_linear_plant"), "linear-single-track"
    nominal, params = NominalSettings(), VehicleParams()
    cfg = quick_config()
    cfg = replace(cfg, data=replace(cfg.data, episodes=10, w_phys_episodes=3, workers=1),
                  train=TrainingConfig(hidden=(16, 16), epochs=2),
                  ablation=replace(cfg.ablation, retrain_epochs=2, dagger_episodes=3))
    data, model, w_phys = tmp_path / "data.npz", tmp_path / "model.safetensors", \
        tmp_path / "w_phys.json"
    ds = collect_dataset(n_episodes=10, seed=0, workers=1, progress=False, plant=plant)
    save_dataset(ds, data)
    save_model(model, train_model(ds, cfg.train, progress=False)[0])
    save_bound(measure_w_phys(Envelope(), 3, 0, progress=False, plant=plant), w_phys)
    inputs = Inputs(tmp_path / "stages", "test", cfg, data, model, w_phys, plant)

    rigid_body = NominalSettings(preview_kinematics="rigid-body")
    assert load_dataset(base_data(inputs, True), rigid_body, params).meta["plant"]["name"] \
        == name
    assert load_bound(w_phys_file(inputs, True)).plant == name
    dagger_model, dagger_data = model_and_data(inputs, False, True)
    rounds = load_dataset(dagger_data, nominal, params)
    assert rounds.meta["plant"]["name"] == name and len(rounds.w) > len(ds.w)
    for v in (Variant("tube", rigid_body=True), Variant("tube-dnn", dagger=True)):
        m = metrics_of(inputs, v, ["dlc-100-0.3"])["dlc-100-0.3"]
        assert m["plant"] == name and m["variant"] == v.name and m["steps"] > 100


def test_report_says_when_the_jacobian_check_was_not_run():
    """The committed runs: on the two-track plant the report has the learned slopes' table; on
    CommonRoad's plant (`jacobian_check` null) one sentence saying it was not checked."""
    from tubempc.experiments.ablation import ablation_markdown

    root = Path(__file__).resolve().parents[2] / "docs"
    runs = [(run, checked) for run, checked in (("reproduction", True),
                                                 ("reproduction-commonroad-std", False))
            if "ablation" in json.loads((root / run / "results.json").read_text())]
    if not runs:
        pytest.skip("the committed runs have no ablation (tubempc reproduce --ablation adds it)")
    for run, checked in runs:
        doc = json.loads((root / run / "results.json").read_text())
        text = "\n".join(ablation_markdown(doc))
        assert (doc["ablation_notes"]["jacobian_check"] is not None) == checked
        assert ("| network's slope error |" in text) == checked
        assert ("not checked on this plant" in text) == (not checked)
