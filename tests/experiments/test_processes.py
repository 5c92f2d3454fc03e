"""Regression tests of issue 33 (busy machines, dying processes, overwrites, unbounded work),
each named after the defect it pins: threads, orphaned workers, silent overwrites, unbounded
work, exit 1 for a user's mistake, quietly different friction tasks, lost collections, slow
start-up and cache keys that a docstring changed."""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from tubempc.control import make_controller
from tubempc.errors import InvalidInputError
from tubempc.experiments.artifacts import PACKAGE_ROOT
from tubempc.experiments.cli import DEFAULT_PLANT, main
from tubempc.experiments.stages import ROOT, code_fingerprint
from tubempc.experiments.sweep import MAX_CASES, cases_from_grid
from tubempc.processes import kept_pool, process_pool, set_threads
from tubempc.sim import plants
from tubempc.sim.friction import parse_mu_profile
from tubempc.sim.scenarios import get_scenario
from tubempc.training import collect
from tubempc.training.collect import Envelope, run_episodes, sample_episodes

REPO = Path(__file__).resolve().parents[2]


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


# --- threads -----------------------------------------------------------------------------------

def _worker_threads() -> list[int]:
    return [i["num_threads"] for i in threadpool_info()]


def test_threads_one_per_process_in_the_cli_and_its_pool_workers():
    """Every process started a BLAS/OpenMP thread per core, pool workers included."""
    set_threads(2)  # at most 2 (a library built for one thread stays at 1)
    assert max(i["num_threads"] for i in threadpool_info()) == 2
    set_threads(1)  # what `tubempc` does by default before any command runs
    assert {i["num_threads"] for i in threadpool_info()} == {1}
    assert os.environ["OMP_NUM_THREADS"] == "1"
    with process_pool(2) as pool:
        assert set(pool.submit(_worker_threads).result()) == {1}


def test_threads_flag_sets_the_count_before_the_command(monkeypatch, capsys):
    seen = {}
    monkeypatch.setattr("tubempc.experiments.cli._cmd_scenarios",
                        lambda args: seen.setdefault("omp", os.environ["OMP_NUM_THREADS"]) and 0)
    assert main(["scenarios", "--threads", "2"]) == 0 and seen["omp"] == "2"
    assert main(["--threads", "1", "scenarios"]) == 0
    assert os.environ["OMP_NUM_THREADS"] == "1"
    assert main(["scenarios", "--threads", "0"]) == 2
    assert _err_line(capsys).startswith("tubempc: error: argument --threads: must be >= 1")


# --- orphans -----------------------------------------------------------------------------------

@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs for two workers")
@pytest.mark.parametrize("command", ["sweep", "collect"])
def test_kill9_of_a_pool_leaves_no_worker_alive(tmp_path, command):
    """After kill -9 of `tubempc sweep`, its workers lived on 22 min later (parent pid 1)."""
    args = (["sweep", "--grid", str(REPO / "examples/grids/quick.toml"), "--out",
             str(tmp_path / "s")] if command == "sweep" else
            ["collect", "--out", str(tmp_path / "d.npz"), "--episodes", "400"])
    proc = subprocess.Popen([sys.executable, "-m", "tubempc.experiments.cli", *args,
                             "--workers", "2"], stderr=subprocess.DEVNULL, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while len(workers := _children(proc.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(workers) >= 2, "the workers never started"
        time.sleep(1.0)
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5.0
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [w for w in workers if _alive(w)] == []
    finally:
        proc.kill()


def _own_pid() -> int:
    return os.getpid()


def test_a_pool_worker_exits_on_sigterm():
    """The workers inherited the parent's SIGTERM handler and survived it as an exception."""
    import tubempc.experiments.cli as cli

    with cli._sigterm_as_interrupt(), process_pool(1) as pool:
        pid = pool.submit(_own_pid).result()
        os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(pid)


def test_a_worker_killed_while_sending_its_result_does_not_hang_the_exit():
    """One `collect --workers 2` in six under load did not exit after Ctrl-C: a worker killed
    while sending its result (60 kB, two writes) left part of a message in the pipe, and the
    pool's thread waited for the rest for ever, and the interpreter's exit for that thread."""
    code = textwrap.dedent("""
        import os, struct, sys, time
        from tubempc.processes import worker_pool

        def half_sent():  # what a worker killed mid-send leaves: a header, part of a body
            queue = sys._getframe(1).f_locals["result_queue"]  # concurrent.futures' worker
            os.write(queue._writer.fileno(), struct.pack("!i", 1000) + b"part")
            time.sleep(60)

        try:
            with worker_pool(1) as pool:
                pool.submit(half_sent)
                time.sleep(1.0)  # the pool's thread is reading the message
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            print("interrupted", flush=True)
    """)
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30)
    assert out.stdout.strip() == "interrupted", out.stderr
    assert time.monotonic() - t0 < 10.0


def test_a_kept_pool_serves_the_next_block_only_with_the_same_token():
    """Each sweep forked a new pool whose workers built every controller, tube and kernel
    again: 3x a warm Ray on the quick grid."""
    with kept_pool(1, "a") as pool:
        first = pool.submit(_own_pid).result()
    with kept_pool(1, "a") as pool:
        assert pool.submit(_own_pid).result() == first
    with kept_pool(1, "b") as pool:
        assert pool.submit(_own_pid).result() != first
    assert not _alive(first)
    with pytest.raises(ZeroDivisionError), kept_pool(1, "b") as pool:
        pool.submit(_own_pid).result()
        raise ZeroDivisionError  # an interrupted block stops and drops its pool
    with kept_pool(1, "b") as pool:
        assert pool.submit(_own_pid).result() != first


# --- silent overwrites -------------------------------------------------------------------------

def test_bound_out_into_the_package_is_refused(capsys):
    """`bound --out <the package's data/w_phys.json>` replaced the packaged bound."""
    target = PACKAGE_ROOT / "data" / "w_phys.json"
    before = target.read_bytes()
    assert main(["bound", "--out", str(target), "--episodes", "1", "--force"]) == 2
    assert "inside the installed tubempc package" in _err_line(capsys)
    assert target.read_bytes() == before


@pytest.mark.parametrize("argv", [["bound", "--episodes", "1"], ["collect", "--episodes", "3"],
                                  ["train", "--data", "DATA", "--epochs", "1",
                                   "--learned-plan-episodes", "0"]])
def test_an_existing_out_is_refused_without_force(tmp_path, capsys, argv):
    """collect, train and bound overwrote an existing --out without asking."""
    out = tmp_path / "existing"
    out.write_text("mine")
    argv = [str(tmp_path / "data.npz") if a == "DATA" else a for a in argv]
    assert main([*argv, "--out", str(out)]) == 2
    assert _err_line(capsys).endswith(f"--out: {str(out)!r} exists; pass --force to replace it")
    assert out.read_text() == "mine"


# --- unbounded work ----------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["collect", "bound"])
def test_episodes_beyond_the_bound_are_refused_before_any_work(tmp_path, capsys, command):
    """`collect --episodes 1000000000000` printed nothing for 10 min while its memory grew."""
    t0 = time.perf_counter()
    assert main([command, "--out", str(tmp_path / "x"), "--episodes", "1000000000000"]) == 2
    assert time.perf_counter() - t0 < 2.0
    assert _err_line(capsys) == ("tubempc: error: --episodes: 1000000000000 exceeds the bound "
                                 "of 100000 episodes (about an hour per worker); pass "
                                 "--unbounded to go past it")
    assert list(tmp_path.iterdir()) == []


def test_a_grid_whose_product_exceeds_the_bound_is_refused_before_any_case_is_built():
    """Axes each within the per-axis cap, product 10^6 cases: the sweep hung silently."""
    doc = {"controllers": ["std"], "scenarios": ["dlc-80-0.85"],
           "speed_kmh": {"start": 40, "stop": 140, "step": 0.1},
           "mu": {"start": 0.2, "stop": 1.0, "step": 0.001}}
    t0 = time.perf_counter()
    with pytest.raises(InvalidInputError, match=rf"grid: \d+ cases exceed the bound of "
                                                rf"{MAX_CASES}; split the grid or pass "
                                                "--unbounded"):
        cases_from_grid(doc)
    assert time.perf_counter() - t0 < 2.0


# --- exit 1 for a user's mistake ---------------------------------------------------------------

@pytest.mark.parametrize("flag", ["--controller", "--plant"])
@pytest.mark.parametrize("body, error", [("raise RuntimeError('boom on import')\n",
                                          "RuntimeError: boom on import"),
                                         ("def make(:\n", "SyntaxError: ")])
def test_a_user_module_that_fails_to_import_exits_2_naming_flag_and_module(
        tmp_path, monkeypatch, capsys, flag, body, error):
    """A user module that raised on import ended in `tubempc: failed: RuntimeError: boom`."""
    name = f"broken_{flag.strip('-')}_{abs(hash(body))}"
    (tmp_path / f"{name}.py").write_text(body)
    monkeypatch.chdir(tmp_path)
    other = ["--controller", "std"] if flag == "--plant" else []
    argv = ["simulate", "--scenario", "tune-dlc-60-0.5", *other, flag, f"{name}:make"]
    assert main(argv) == 2
    line = _err_line(capsys)
    assert line.startswith(f"tubempc: error: {flag}: importing module {name!r} failed: {error}")
    assert main([*argv, "-v"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and f"{name}.py" in err  # the user's traceback under -v


@pytest.mark.parametrize("controller, option, source",
                         [("tube-dnn", "model", "model_file"), ("tube-dnn", "bound", "model_file"),
                          ("tube", "bound", "w_phys_file")])
def test_a_grid_option_that_collides_with_a_fixed_argument_is_refused_by_name(
        controller, option, source):
    """It ended in `TypeError: from_options() got multiple values for keyword 'model'`."""
    with pytest.raises(InvalidInputError, match=rf"^{option}: set by the factory from {source}"):
        make_controller(controller, **{option: "x"})


# --- quietly different tasks -------------------------------------------------------------------

@pytest.mark.parametrize("spec", ["step:0.3@99999", "patch:0.3@200+100", "ramp:0.5@240+20"])
def test_a_friction_change_beyond_the_path_is_refused(capsys, spec):
    """`--mu-profile step:0.3@99999` was accepted and the friction never changed."""
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85",
                 "--mu-profile", spec]) == 2
    assert "beyond the path's end" in _err_line(capsys)


def test_the_path_sizing_under_a_profile_is_stated(tmp_path, capsys):
    """Any profile re-sizes the path to its lowest mu; the table's header said mu 0.85."""
    task = get_scenario("dlc-80-0.85").with_friction(parse_mu_profile("step:0.3@mid"))
    assert task.mu_design == 0.3 and "at mu 0.3" in task.describe()
    out = tmp_path / "m.json"
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85", "--mu-profile",
                 "step:0.3@mid", "--mu-knowledge", "stale", "--json", str(out)]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert ("mu 0.85 then step:0.3@mid, path sized to mu 0.3, controller told stale"
            in header)
    metrics = json.loads(out.read_text())
    assert metrics["mu_design"] == 0.3 and metrics["mu_profile"] == "step:0.3@mid"


# --- an interrupted collect lost everything ----------------------------------------------------

def test_an_interrupted_collect_resumes_bit_identically(tmp_path, monkeypatch):
    """An interrupted `collect` lost every episode it had (86 of 300)."""
    specs = sample_episodes(Envelope(), 5, seed=3)
    journal = tmp_path / "d.npz.partial"
    whole = run_episodes(specs, progress=False, journal=journal)
    for index in (1, 3):  # as if killed before these two finished
        (journal / f"episode-{index:07d}.npz").unlink()
    ran: list[int] = []
    plain = collect.run_episode
    monkeypatch.setattr(collect, "run_episode",
                        lambda spec, *a: ran.append(spec.index) or plain(spec, *a))
    resumed = run_episodes(specs, progress=False, journal=journal)
    assert ran == [1, 3]
    for a, b in zip(whole, resumed, strict=True):
        assert a.spec == b.spec and a.lost_control == b.lost_control
        for name in ("x", "mu", "u", "delta", "v_x", "rho", "plan_x", "plan_u"):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    other = sample_episodes(Envelope(), 5, seed=4)
    with pytest.raises(InvalidInputError, match="holds the episodes of another collection"):
        run_episodes(other, progress=False, journal=journal)


# --- start-up ----------------------------------------------------------------------------------

def test_help_and_version_load_no_numerical_library():
    """`tubempc --help` took 5.5 s: the numerical stack loaded before the parser ran."""
    code = textwrap.dedent("""
        import sys
        from tubempc.experiments.cli import main
        for argv in (["--version"], ["--help"], ["simulate", "--help"]):
            try:
                main(argv)
            except SystemExit:
                pass
        heavy = [m for m in ("numpy", "scipy", "numba", "pandas", "torch") if m in sys.modules]
        assert heavy == [], heavy
    """)
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_the_clis_default_plant_is_the_librarys():
    assert DEFAULT_PLANT == plants.DEFAULT_PLANT


# --- cache keys --------------------------------------------------------------------------------

def test_a_docstring_or_comment_change_leaves_every_key_unchanged(tmp_path):
    """A stage's key hashed the source of the whole package: a docstring fix made every
    committed artefact stale."""
    copy = tmp_path / "tubempc"
    shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns("__pycache__", "data"))
    entries = [(), ("tubempc.experiments.ablation",)]
    before = [code_fingerprint(*e, root=copy) for e in entries]
    mpc = copy / "control" / "mpc.py"
    text = mpc.read_text()
    doc_end = text.index('"""', 3)
    mpc.write_text(text[:doc_end] + " Reworded." + text[doc_end:] + "\n# a comment\n")
    commonroad = copy / "sim" / "commonroad.py"  # reached only by a name in a string
    commonroad.write_text(commonroad.read_text().replace("\n\n\n", "\n\n\n# note\n\n\n", 1))
    assert [code_fingerprint(*e, root=copy) for e in entries] == before
    commonroad.write_text(commonroad.read_text() + "\nCHANGED = 1\n")
    after = [code_fingerprint(*e, root=copy) for e in entries]
    assert all(a != b for a, b in zip(after, before, strict=True))


def test_stop_pool_waits_for_every_worker_then_ends_the_pools_thread(monkeypatch):
    """`multiprocessing.connection.wait` returns as soon as one sentinel is ready: reported
    one worker at a time (as it may be under load), `stop_pool` still waits for both, closes
    the result pipe's write end and leaves the pool's thread finished (before, the pipe stayed
    open and `collect` could hang at exit after Ctrl-C, its thread reading a half message)."""
    import concurrent.futures
    import multiprocessing
    import multiprocessing.connection

    from tubempc.processes import stop_pool

    pool = concurrent.futures.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context(
        "fork"))
    assert list(pool.map(abs, [-1, -2, -3, -4])) == [1, 2, 3, 4]  # both workers started
    real_wait = multiprocessing.connection.wait
    monkeypatch.setattr(multiprocessing.connection, "wait",
                        lambda objects, timeout=None: real_wait(objects, timeout)[:1])
    writer, thread = pool._result_queue._writer, pool._executor_manager_thread
    stop_pool(pool)
    assert writer.closed and not thread.is_alive()
