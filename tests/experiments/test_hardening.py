"""Regression tests of issue 15's failure classes, one (or a few) per class, each named after
it. The classes fixed earlier keep their tests where they were written:
`test_cli.py::test_an_output_never_overwrites_an_input_or_a_device` (an output equal to an input,
a device node), `test_cli.py::test_argparse_keeps_the_projects_message` (argparse swallowing
the message, `--workers 64`), `test_cli.py::test_help_gives_the_defaults`,
`test_reproduce.py::test_second_run_reuses_every_stage` (a cached stage's seconds),
`test_reproduce.py::test_quick_report_opens_with_a_smoke_test_banner` and
`test_reproduce.py::test_config_values_of_the_wrong_type_are_refused_by_name`."""

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import save_file

import tubempc
from tubempc.control import make_controller, register_controller
from tubempc.control.tube_dnn import default_model_path
from tubempc.errors import InvalidInputError
from tubempc.experiments import cli
from tubempc.experiments.artifacts import remove_stale
from tubempc.experiments.cli import main
from tubempc.experiments.config import load_config
from tubempc.experiments.report import HEADLINE, reduction_text
from tubempc.experiments.stages import cached_stage
from tubempc.learning.model_file import load_model, save_model
from tubempc.sim.envelope import BUILT_FOR_MU, BUILT_FOR_SPEED_KMH, outside_built_for
from tubempc.sim.plants import make_plant
from tubempc.sim.scenarios import Scenario, get_scenario
from tubempc.training.collect import Envelope
from tubempc.training.dataset import _hash_arrays, load_dataset, save_dataset
from tubempc.vehicle import NominalSettings, VehicleParams

ROOT = Path(__file__).resolve().parents[2]


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


# --- data lost -------------------------------------------------------------------------------

def test_sigterm_while_writing_removes_the_part_file_and_says_interrupted(tmp_path, capsys,
                                                                         monkeypatch):
    """SIGTERM used to kill the process where it stood, leaving a 0-byte hidden `.part`."""
    from tubempc.experiments import artifacts

    seen: list[str] = []
    plain_json_safe = artifacts.json_safe

    def terminated_while_writing(obj):
        seen.extend(p.name for p in tmp_path.iterdir())
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises here
        return plain_json_safe(obj)

    monkeypatch.setattr(artifacts, "json_safe", terminated_while_writing)
    previous = signal.getsignal(signal.SIGTERM)
    code = main(["simulate", "--controller", "std", "--scenario", "tune-dlc-60-0.5",
                 "--json", str(tmp_path / "m.json")])
    assert code == 1 and _err_line(capsys) == "tubempc: interrupted"
    assert any(n.endswith(".part") for n in seen)  # it was there while writing ...
    assert list(tmp_path.iterdir()) == []  # ... and nothing is left
    assert signal.getsignal(signal.SIGTERM) == previous  # the handler is restored


# --- interrupts that do not stop ---------------------------------------------------------------

def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _as_from_a_terminal() -> None:
    """SIGINT and SIGTERM at their defaults and unblocked in the child, as a shell in a
    terminal starts a command: a child inherits an ignored or blocked signal across exec, and
    the test runner's process sometimes has SIGINT so (the CLI then ran all 400 episodes,
    exit 0; reproduced by starting it with SIGINT ignored or blocked)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs for two workers")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_during_collect_stops_the_workers_at_once(tmp_path, sig):
    """Ctrl-C (or SIGTERM) used to leave the workers running every queued episode (8-19 s)."""
    proc = subprocess.Popen([sys.executable, "-m", "tubempc.experiments.cli", "collect",
                             "--out", str(tmp_path / "d.npz"), "--episodes", "400",
                             "--workers", "2"], stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            preexec_fn=_as_from_a_terminal)
    try:
        deadline = time.monotonic() + 60
        while len(workers := _children(proc.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(workers) == 2, "the workers never started"
        time.sleep(1.0)  # episodes are running
        t0 = time.monotonic()
        proc.send_signal(sig)
        code = proc.wait(timeout=30)
        stopped_in = time.monotonic() - t0
    finally:
        proc.kill()
    assert code == 1 and proc.stderr.read().strip().splitlines()[-1] == "tubempc: interrupted"
    assert stopped_in < 5.0  # 400 episodes on two workers take about a minute
    time.sleep(0.5)
    assert [w for w in workers if Path(f"/proc/{w}").exists()] == []
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz.partial"]  # the episodes kept


def test_systemerror_of_a_compiled_function_interrupted_by_ctrl_c_says_interrupted(
        capsys, monkeypatch):
    """One single-worker Ctrl-C in four ended in `SystemError: CPUDispatcher(...) returned a
    result with an exception set` (numba) instead of "interrupted"."""
    def interrupted_inside_numba(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(<function step>) returned a result with an "
                              "exception set") from exc

    monkeypatch.setattr(cli, "_cmd_scenarios", interrupted_inside_numba)
    assert main(["scenarios"]) == 1
    assert _err_line(capsys) == "tubempc: interrupted"


# --- exit 1 where the input is at fault -------------------------------------------------------

@pytest.mark.parametrize("speed", ["1e9", "1e300", "501"])
def test_extreme_speed_is_refused_before_the_root_finder(speed, capsys):
    """1e9 km/h reached a root finder: `failed: ValueError: f(a) and f(b) must have
    different signs`, exit 1."""
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85",
                 "--speed-kmh", speed]) == 2
    assert _err_line(capsys).startswith("tubempc: error: --speed-kmh: must lie in [5, 500] km/h")


def test_data_file_lacking_a_metadata_key_is_refused_by_name(small_dataset, tmp_path):
    """A data file whose metadata lacked a key (or held one of the wrong type, or arrays of the
    wrong shape under a matching hash) ended in a KeyError, exit 1."""
    path = tmp_path / "d.npz"
    save_dataset(small_dataset, path)
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays.pop("meta")))

    def write(meta_doc, arrays_=arrays, name="edited.npz"):
        target = tmp_path / name
        np.savez(target, **arrays_, meta=np.array(json.dumps(meta_doc)))
        return target

    for key in ("nominal", "params_fingerprint", "splits", "seed"):
        edited = write({k: v for k, v in meta.items() if k != key})
        with pytest.raises(InvalidInputError, match=f"{edited.name}.*have no '{key}'"):
            load_dataset(edited, NominalSettings(), VehicleParams())
    edited = write(dict(meta, nominal={"Ts": 0.05}))
    with pytest.raises(InvalidInputError, match="'nominal' have no 't_pre'"):
        load_dataset(edited, NominalSettings(), VehicleParams())
    edited = write(dict(meta, splits="train"))
    with pytest.raises(InvalidInputError, match="'splits' must be a dict"):
        load_dataset(edited, NominalSettings(), VehicleParams())
    wrong = dict(arrays, w=arrays["w"][:, :3])
    edited = write(dict(meta, content_hash=_hash_arrays(wrong)), wrong)
    with pytest.raises(InvalidInputError, match=r"array 'w' has shape"):
        load_dataset(edited, NominalSettings(), VehicleParams())


def test_corrupt_stage_file_in_the_cache_is_refused_naming_it_with_the_force_hint(tmp_path):
    """A truncated stage file of the cache used to fail later without its name or a hint."""
    def compute(tmp):
        Path(tmp).write_text('{"a": [1, 2, 3]}')

    path, _, cached = cached_stage(tmp_path, "stage", "k" * 64, ".json", compute, False)
    assert not cached and cached_stage(tmp_path, "stage", "k" * 64, ".json", compute,
                                       False)[2]
    path.write_text(path.read_text()[:5])  # truncated
    with pytest.raises(InvalidInputError, match=f"stage file '{path}'.*--force"):
        cached_stage(tmp_path, "stage", "k" * 64, ".json", compute, False)
    assert not cached_stage(tmp_path, "stage", "k" * 64, ".json", compute, True)[2]  # --force
    record = path.with_name(path.name.replace(".json", ".stage.json"))
    record.write_text("{not json")
    with pytest.raises(InvalidInputError, match="stage record.*--force"):
        cached_stage(tmp_path, "stage", "k" * 64, ".json", compute, False)


# --- messages that name the wrong thing ---------------------------------------------------------

def test_one_kmh_is_refused_as_the_speed_given_not_a_derived_value(capsys):
    """1 km/h was reported as `v_x: must be a finite positive number, got -0.2`."""
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85",
                 "--speed-kmh", "1"]) == 2
    line = _err_line(capsys)
    assert "--speed-kmh" in line and "got 1" in line and "-0.2" not in line


def test_overflowing_model_is_refused_naming_the_file(tmp_path):
    """Weights that overflow float32 were refused as `w: must be finite`, no file named (or
    accepted, the forward pass returning inf)."""
    with safe_open(default_model_path(), framework="numpy") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    for name, scale in (("layers.0.weight", 1e300), ("w_std", 1e308)):
        edited = dict(tensors, **{name: tensors[name] * scale})
        path = tmp_path / f"{name}.safetensors"
        save_file(edited, path, meta)
        with pytest.raises(InvalidInputError, match=f"model file {path}: layers: overflow"):
            load_model(path, NominalSettings(), VehicleParams())


def test_npz_with_pickled_objects_never_suggests_allow_pickle(tmp_path):
    """np.load's `Object arrays cannot be loaded when allow_pickle=False` reached the user."""
    path = tmp_path / "d.npz"
    np.savez(path, meta=np.array([{"format": "x"}], dtype=object))
    with pytest.raises(InvalidInputError) as exc:
        load_dataset(path, NominalSettings(), VehicleParams())
    assert "allow_pickle" not in str(exc.value) and "object arrays" in str(exc.value)
    assert str(path) in str(exc.value)
    text = tmp_path / "grid.toml"
    text.write_text('scenarios = ["dlc-80-0.85"]\n')
    with pytest.raises(InvalidInputError, match="not an .npz archive") as exc:
        load_dataset(text, NominalSettings(), VehicleParams())
    assert "allow_pickle" not in str(exc.value)


def test_error_messages_stay_on_one_line(capsys, monkeypatch):
    """A message quoting a file's text (a TOML or numpy error) could span several lines."""
    def multi_line(args):
        raise InvalidInputError("config 'x.toml': not valid TOML (Invalid value\n(at line 2))")

    monkeypatch.setattr(cli, "_cmd_scenarios", multi_line)
    assert main(["scenarios"]) == 2
    assert _err_line(capsys).endswith("(Invalid value (at line 2))")


# --- accepted when it should not be -----------------------------------------------------------

def test_speed_outside_what_the_artefacts_were_built_for_warns(caplog):
    """400 km/h ran with no warning to a 14.6-m RMSE."""
    with caplog.at_level(logging.WARNING):
        tubempc.run("std", "dlc-80-0.85", speed_kmh=400)
    assert any("outside what the shipped W_phys, model and tuning were built for" in r.message
               for r in caplog.records)
    assert outside_built_for(get_scenario("dlc-80-0.85")) is None
    assert outside_built_for(get_scenario("dlc-80-0.85").with_overrides(mu=1.2)) is not None
    # the warning's envelope is the collection's (what W_phys and the model were measured on)
    assert (BUILT_FOR_SPEED_KMH, BUILT_FOR_MU) == (Envelope().speed_kmh, Envelope().mu)


def test_model_header_w_err_differing_from_its_provenance_is_refused(tmp_path):
    """An empty or absurd `w_err` in the header was ignored while the provenance's copy was
    used: one source of truth, or the file is refused by name."""
    with safe_open(default_model_path(), framework="numpy") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    header = json.loads(meta["tubempc"])
    for name, w_err in (("empty", []), ("absurd", [[1e300] * 4] * 10)):
        path = tmp_path / f"{name}.safetensors"
        save_file(tensors, path, {"tubempc": json.dumps(dict(header, w_err=w_err))})
        with pytest.raises(InvalidInputError, match=f"{path}.*header's w_err"):
            make_controller("tube-dnn", model_file=path)
    make_controller("tube-dnn")  # the shipped file is consistent


def test_config_workers_beyond_the_cpus_is_refused(tmp_path):
    """`[data] workers = 64` on 2 cores was accepted (the flag `--workers` was bounded)."""
    path = tmp_path / "c.toml"
    path.write_text(f"[data]\nworkers = {(os.cpu_count() or 1) + 1}\n")
    with pytest.raises(InvalidInputError, match=r"\[data\] workers: .* exceeds the"):
        load_config(path)


def test_api_workers_beyond_the_cpus_are_capped_with_a_warning(monkeypatch, caplog):
    """`collect_dataset(workers=64)` from the API forked 64 processes on 2 cores; now it uses
    the CPUs there are (the data are the same for any number) and says so."""
    from tubempc.training import collect

    monkeypatch.setattr(collect.os, "cpu_count", lambda: 1)  # so the cap is one process
    monkeypatch.setattr(collect.concurrent.futures, "ProcessPoolExecutor", None)  # never used
    specs = collect.sample_episodes(collect.Envelope(), 1, 3)
    with caplog.at_level("WARNING", logger="tubempc.training.collect"):
        (data,) = collect.run_episodes(specs, 64, progress=False)
    assert "workers = 64 exceeds the 1 CPUs of this machine: using 1" in caplog.text
    assert len(data.x) > 100


def test_register_controller_of_a_non_callable_is_refused():
    with pytest.raises(InvalidInputError, match="factory for 'not-callable' must be callable"):
        register_controller("not-callable", 5)  # type: ignore[arg-type]


# --- Python API -----------------------------------------------------------------------------

def test_numpy_scalars_are_valid_in_the_python_api():
    """np.int64(90) and np.float32(0.5) were refused (`must be a finite positive number`)."""
    task = get_scenario("dlc-80-0.85").with_overrides(speed_kmh=np.int64(90),
                                                      mu=np.float32(0.5),
                                                      severity=np.float64(0.7))
    assert (task.speed_kmh, task.mu) == (90.0, 0.5) and type(task.speed_kmh) is float
    ctrl = make_controller("tube-dnn", iterations=np.int64(2), alpha=np.float32(0.9))
    assert ctrl.config.iterations == 2 and type(ctrl.config.iterations) is int
    assert VehicleParams().with_overrides({"mass": np.float32(1800)}).m == 1800.0
    assert VehicleParams(m=np.float32(1800)).m == 1800.0
    result = tubempc.run("std", "tune-dlc-60-0.5", speed_kmh=np.int64(60), mu=np.float32(0.5),
                         plant_params={"mass": np.int64(1600)})
    json.dumps(result.metrics.record())  # Python numbers all the way to the metrics


@pytest.mark.parametrize("call, named", [
    (lambda: make_controller(5), "controller: must be a name"),
    (lambda: make_controller("std", weights="abc"), "weights: must be of type MPCWeights"),
    (lambda: make_controller("std", params={"m": 1}), "params: must be of type VehicleParams"),
    (lambda: make_controller("tube", w_phys_file=5), "w_phys_file: must be a file name"),
    (lambda: make_controller("tube", lqr="x"), "lqr: must be of type LQRWeights"),
    (lambda: make_controller("tube-dnn", model_file=["a"]), "model_file: must be a file name"),
    (lambda: make_controller("tube-dnn", nominal="x"), "nominal: must be a NominalSettings"),
    (lambda: make_plant(None), "plant: must be a name"),
    (lambda: make_plant("two-track", {"m": 1}), "plant params: must be VehicleParams"),
    (lambda: tubempc.run("std", ["dlc-80-0.85"]), "scenario: must be a name"),
    (lambda: tubempc.run("std", plant_params="mass"), "plant_params: must map"),
    (lambda: Scenario("x", "oval", 80, 0.5, 0.7, False, ""), "kind: must be one of"),
    (lambda: Scenario(5, "dlc", 80, 0.5, 0.7, False, ""), "id: must be a non-empty string"),
    (lambda: get_scenario("dlc-80-0.85").with_overrides(speed_kmh=True), "speed_kmh"),
])
def test_wrong_typed_options_raise_invalid_input_naming_them(call, named):
    """They raised raw AttributeError / TypeError (or were accepted and failed later)."""
    with pytest.raises(InvalidInputError, match=named):
        call()


# --- small ----------------------------------------------------------------------------------

def test_model_files_are_written_0644_like_everything_else(tmp_path, small_model):
    """safetensors' save_file wrote 0600; the rename carried it to the model file."""
    from tubempc.experiments.artifacts import write_all_atomic

    umask = os.umask(0o022)
    try:
        save_model(tmp_path / "a.safetensors", small_model)
        write_all_atomic({tmp_path / "b.safetensors":
                          lambda tmp: save_model(tmp, small_model)})
    finally:
        os.umask(umask)
    for name in ("a.safetensors", "b.safetensors"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644


def test_stale_figures_of_an_earlier_run_are_removed(tmp_path):
    """An old fig2.png survived next to a new report of another configuration."""
    for name in ("fig2.png", "fig3.png", "fig-paper-80-0.85.png", "notes.png", "fig4.txt"):
        (tmp_path / name).write_bytes(b"x")
    removed = remove_stale(tmp_path, "fig*.png", [tmp_path / "fig3.png"])
    assert [p.name for p in removed] == ["fig-paper-80-0.85.png", "fig2.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig3.png", "fig4.txt", "notes.png"]


def test_headline_sign_is_the_same_in_readme_report_and_cli(tmp_path, capsys, monkeypatch):
    """README said -29.6 %, the report 56.1 %, the CLI +56.1 % reduction: one number, one
    sign, one wording (positive = the Tube-DNN-MPC's lateral RMSE is the smaller)."""
    from tubempc.experiments import reproduce

    doc = json.loads((ROOT / "docs/reproduction/results.json").read_text())
    readme = (ROOT / "README.md").read_text()
    report = (ROOT / "docs/reproduction/report.md").read_text()
    monkeypatch.setattr(reproduce, "reproduce", lambda *args, **kwargs: doc)
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    for sid, red in doc["reduction_vs_tube_pct"].items():
        by = doc["scenarios"][sid]
        assert (red > 0) == (by["tube-dnn"]["rmse_e_y_m"] < by["tube"]["rmse_e_y_m"])
        assert f"**{reduction_text(red)}**" in readme
        assert f"| `{sid}` | {reduction_text(red)} |" in report
        assert f"{sid}: {HEADLINE}: {reduction_text(red)}" in printed
    assert "+" not in printed.replace("module:factory", "")


def test_absurd_disturbance_bound_is_refused_naming_the_file(tmp_path):
    """A W_phys of 1e300 per step was accepted (the tube's volume overflowed)."""
    from tubempc.control.bound import default_w_phys_path

    doc = json.loads(default_w_phys_path().read_text())
    doc["w_bar"]["q90"] = [[1e300] * 4]
    path = tmp_path / "w.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InvalidInputError, match=f"bound file '{path}'.*not a plausible"):
        make_controller("tube", w_phys_file=path)


# --- found by the fuzz suite (tests/fuzz) ------------------------------------------------------

@pytest.mark.parametrize("argv, named", [
    (["simulate", "--controller", "std", "--scenario", "tune-dlc-60-0.5", "--plant",
      "os:getcwd"], "plant: 'os:getcwd' cannot be called"),
    (["simulate", "--controller", "builtins:dict", "--scenario", "tune-dlc-60-0.5"],
     "controller: 'builtins:dict' returned a dict, not a controller"),
])
def test_user_factory_that_is_not_a_controller_or_plant_is_refused_naming_it(argv, named,
                                                                              capsys):
    """`--plant os:getcwd` ended in `failed: TypeError`, exit 1."""
    assert main(argv) == 2
    assert named in _err_line(capsys)


@pytest.mark.parametrize("text, named", [
    ("case = false", "case: must be an array of tables"),
    ("speed_kmh = {start = 0, stop = 1e300, step = 1e-300}", "speed_kmh: a range of at most"),
    ("speed_kmh = {start = 0, stop = inf, step = 1}", "speed_kmh: a range of at most"),
])
def test_grid_values_of_the_wrong_shape_are_refused_by_name(text, named, tmp_path):
    """`case = false` raised TypeError; a range of 1e600 values hung or overflowed."""
    from tubempc.experiments.sweep import load_grid

    path = tmp_path / "g.toml"
    path.write_text(f'controllers = ["std"]\nscenarios = ["dlc-80-0.85"]\n{text}\n')
    with pytest.raises(InvalidInputError, match=named):
        load_grid(path)


def test_zip_level_corruption_of_a_data_file_is_refused_naming_it(small_dataset, tmp_path):
    """A flipped bit inside a compressed member raised zlib.error, exit 1."""
    import struct
    import zlib

    path = tmp_path / "d.npz"
    save_dataset(small_dataset, path)
    blob = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", blob[26:30])  # the first member's header
    blob[30 + name_len + extra_len] = 0xFF  # its deflate stream: block type 3 (invalid)
    path.write_bytes(bytes(blob))
    with pytest.raises(zlib.error):  # what numpy raises (the case the loader missed)
        with np.load(path) as f:
            [f[k] for k in f.files]
    with pytest.raises(InvalidInputError, match=f"data file '{path}': not a readable"):
        load_dataset(path, NominalSettings(), VehicleParams())


@pytest.mark.parametrize("options, named", [
    ({"min_authority": None}, "min_authority: must be a number, got None"),
    ({"statistic": 90}, "statistic: must be a string"),
    ({"feedforward": "yes"}, "feedforward: must be true or false"),
])
def test_option_of_the_wrong_type_is_refused_by_its_annotation(options, named):
    """`min_authority=None` raised `TypeError: '<' not supported`."""
    with pytest.raises(InvalidInputError, match=named):
        make_controller("tube", **options)
