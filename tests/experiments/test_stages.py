"""The declared stages and their runner (`stages.Stage`, `run_stages`, `StageRunner`): keys,
reuse, recomputation downstream, failures, `force`, and what a run records."""

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tubempc.experiments.stages import Stage, StageRun, StageRunner, file_hash, run_stages


@dataclass
class Ctx:
    folder: Path
    text: str = "one"  # the first stage's input
    force: bool = False
    fail: bool = False  # the second stage's compute raises
    artefacts: dict[str, Path] = field(default_factory=dict)
    computed: list[str] = field(default_factory=list)


def _first(c: Ctx, tmp: str) -> None:
    c.computed.append("first")
    Path(tmp).write_text(c.text)


def _second(c: Ctx, tmp: str) -> None:
    c.computed.append("second")
    Path(tmp).write_text(c.artefacts["first"].read_text().upper())
    if c.fail:
        raise RuntimeError("interrupted")


STAGES = [Stage("first", ".txt", lambda c: ("first", c.text), _first, title="stage 1/2"),
          Stage("second", ".txt", lambda c: ("second", file_hash(c.artefacts["first"])),
                _second, kind="derived")]


def test_a_second_run_reuses_both_and_a_changed_input_recomputes_downstream(tmp_path):
    ctx = Ctx(tmp_path)
    run = run_stages(STAGES, ctx)
    assert ctx.computed == ["first", "second"] and run.cached == frozenset()
    assert run.paths["second"].read_text() == "ONE" and run.paths == ctx.artefacts
    assert list(run.seconds) == ["first", "derived"]  # by kind, in the order they ran
    files = sorted(tmp_path.iterdir())

    again = Ctx(tmp_path)
    rerun = run_stages(STAGES, again)
    assert again.computed == [] and rerun.cached == {"first", "derived"}
    assert rerun.paths == run.paths and sorted(tmp_path.iterdir()) == files
    assert rerun.seconds == run.seconds  # a reused stage: the seconds it took when computed

    changed = Ctx(tmp_path, text="two")  # the first's input: both recomputed, new keys
    third = run_stages(STAGES, changed)
    assert changed.computed == ["first", "second"] and third.cached == frozenset()
    assert third.paths["second"].read_text() == "TWO"
    assert third.paths["first"] != run.paths["first"]
    assert third.paths["second"] != run.paths["second"]

    forced = Ctx(tmp_path, force=True)  # --force: redone under the same names
    assert run_stages(STAGES, forced).paths == run.paths
    assert forced.computed == ["first", "second"]


def test_a_failing_compute_leaves_no_artefact_and_the_next_run_resumes(tmp_path):
    ctx = Ctx(tmp_path, fail=True)
    with pytest.raises(RuntimeError, match="interrupted"):
        run_stages(STAGES, ctx)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("second")) == []
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file
    resumed = Ctx(tmp_path)
    run = run_stages(STAGES, resumed)
    assert resumed.computed == ["second"] and run.cached == {"first"}  # the first is reused


def test_the_runner_runs_a_stage_once_and_records_what_it_did(tmp_path, caplog):
    import logging

    after: list[Path] = []
    stage = Stage("first", ".txt", lambda c: ("first", c.text), _first,
                  after=lambda c: after.append(c.artefacts["first"]))
    runner = StageRunner()
    ctx = Ctx(tmp_path, force=True)
    with caplog.at_level(logging.INFO):
        assert runner.run(stage, ctx) == runner.run(stage, ctx)  # once per runner, even forced
    assert ctx.computed == ["first"] and len(after) == 1
    assert [r.getMessage() for r in caplog.records][-1].startswith("stage first: done (")
    record = runner.record()
    assert record.cached == frozenset() and list(record.seconds) == ["first"]
    again = StageRunner()  # another run: the artefact reused, recorded under the stage's kind
    again.run(Stage("first", ".txt", lambda c: ("first", c.text), _first, kind="calibrate"),
              Ctx(tmp_path))
    record = runner.record().merged(again.record())
    assert record.cached == {"calibrate"} and record.seconds["calibrate"] >= 0.0
    assert StageRunner(announce=False).record() == StageRun()

    ablation = StageRun({}, {"train": 1.0, "simulate": 2.0}, frozenset({"train"}))
    merged = record.merged(ablation.prefixed("ablation-"))
    assert list(merged.seconds) == ["first", "calibrate", "ablation-train", "ablation-simulate"]
    assert merged.cached == {"calibrate", "ablation-train"}
