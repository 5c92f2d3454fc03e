"""The fuzz suite's property and its tally.

`run_cli(argv, sandbox)` runs `tubempc` in this process (`cli.main`), with stderr and every log
record captured, and checks the contract: exit 0 (or the input validated up to the expensive
work, which the suite stubs: `WorkReached`), or exit 2 with exactly one stderr line that
names something the user gave (a flag of the command, a value, a file); never exit 1, never a
traceback; and no file of the sandbox touched except the run's declared outputs (none at all
when the input is refused). `TALLY` counts every case for the session summary line
(conftest.py) and docs/method.md.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import logging
import os
import shutil
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from hypothesis import HealthCheck, settings

from tubempc.errors import InvalidInputError
from tubempc.experiments.cli import build_parser, main

TALLY: Counter[str] = Counter()  # tried, refused, accepted, crashes, corrupted
SCALE = int(os.environ.get("TUBEMPC_FUZZ_SCALE", "1"))  # > 1: a longer campaign (not in CI)


def fuzz_settings(examples: int) -> settings:
    """Deterministic settings of `examples` cases (times TUBEMPC_FUZZ_SCALE), no deadline."""
    return settings(max_examples=examples * SCALE, deadline=None, derandomize=True,
                    database=None, suppress_health_check=list(HealthCheck))


class WorkReached(BaseException):  # not an error: the input passed validation
    """Raised by the suite's stubs of the expensive work (collection, training, reproduce,
    sweeps): the command accepted its input. A BaseException, so `main` lets it through."""


@dataclass(frozen=True)
class Outcome:
    code: int | str  # the exit code, or "work" (validated up to the stubbed work)
    stderr: str
    stdout: str


_HASHES: dict[tuple[str, int, int, int], str] = {}  # (path, inode, size, mtime) -> SHA-256


def snapshot(root: Path) -> dict[str, tuple[int, str]]:
    """Every file under `root`: relative path -> (mtime_ns, SHA-256); a file's hash is
    recomputed only when its inode, size or mtime changed."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not p.is_symlink() and "__pycache__" not in p.parts:
            st = p.stat()
            key = (str(p), st.st_ino, st.st_size, st.st_mtime_ns)
            if key not in _HASHES:
                _HASHES[key] = hashlib.sha256(p.read_bytes()).hexdigest()
            out[str(p.relative_to(root))] = (st.st_mtime_ns, _HASHES[key])
    return out


def touched(before: dict[str, tuple[int, str]], after: dict[str, tuple[int, str]]) -> set[str]:
    """Files created, removed or changed between two snapshots."""
    return {k for k in before.keys() | after.keys() if before.get(k) != after.get(k)}


def _candidates(argv: Sequence[str]) -> set[str]:
    """What a message may name: the tokens given, their file names, and the command's flags
    (a missing required flag is named though not given), with '_' forms of the flags."""
    names = set()
    for token in argv:
        names.add(token)
        names.add(Path(token).name)
        names.update(part for part in token.split("=") if part)
    names.update(_flags(argv[0] if argv else ""))
    names.update({"command", "argument", "arguments"})  # argparse: a missing or unknown one
    return {n for n in names if len(n) >= 2}


@functools.cache
def _flags(command: str) -> frozenset[str]:
    """The option strings of `command` (or of the top level), and their '_' forms."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    names = set()
    for action in sub.choices.get(command, parser)._actions:
        for flag in action.option_strings:
            names.update({flag, flag.lstrip("-").replace("-", "_")})
    return frozenset(names)


def names_the_input(line: str, argv: Sequence[str]) -> bool:
    """Whether the one error line names something of the user's input."""
    return any(n in line for n in _candidates(argv))


@contextlib.contextmanager
def captured() -> Iterable[tuple[io.StringIO, io.StringIO]]:
    """stdout and stderr of the command, with every log record written to its stderr (as the
    console script's logging.basicConfig does)."""
    out, err = io.StringIO(), io.StringIO()
    handler = logging.StreamHandler(err)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger()
    level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            yield out, err
    finally:
        root.removeHandler(handler)
        root.setLevel(level)


def run_cli(argv: Sequence[str], sandbox: Path, outputs: Iterable[str] = (),
            must_name: str | None = None) -> Outcome:
    """Run `tubempc argv` in `sandbox` (the working directory) and check the property; the
    declared `outputs` (paths of --out / --json) may be written when the command succeeds;
    `must_name`: the refusal must name it (the one bad file of a file fuzzer)."""
    argv = list(argv)
    before = snapshot(sandbox)
    cwd = os.getcwd()
    os.chdir(sandbox)
    try:
        with captured() as (out, err), warnings.catch_warnings(record=True) as warned:
            _python_default_filters()  # a warning the console script shows is a stderr line
            try:
                code: int | str = main(argv)
            except WorkReached:
                code = "work"
            except SystemExit as exc:  # --help, --version
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        os.chdir(cwd)
    outcome = Outcome(code, err.getvalue() + "".join(
        f"{w.category.__name__}: {w.message}\n" for w in warned), out.getvalue())
    TALLY["tried"] += 1
    lines = outcome.stderr.strip().splitlines()
    changed = touched(before, snapshot(sandbox))
    allowed = _allowed(sandbox, outputs)
    try:
        assert "Traceback" not in outcome.stderr + outcome.stdout, outcome
        assert code in (0, 2, "work"), outcome
        if code == 2:
            assert len(lines) == 1 and lines[0].startswith("tubempc: error: "), outcome
            assert names_the_input(lines[0], argv), (lines[0], argv)
            if must_name is not None:
                assert must_name in lines[0], (must_name, lines[0])
    except AssertionError:
        TALLY["crashes"] += 1
        raise
    bad = {c for c in changed if code == 2 or not any(_under(sandbox / c, a) for a in allowed)}
    restore(sandbox, changed)
    if bad:
        TALLY["corrupted"] += 1
        raise AssertionError(f"files touched outside the outputs: {sorted(bad)} ({outcome})")
    TALLY["refused" if code == 2 else "accepted"] += 1
    return outcome


def _python_default_filters() -> None:
    """The warning filters of a plain `python` process (pytest installs its own)."""
    warnings.simplefilter("default")
    for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning,
                     ResourceWarning):
        warnings.simplefilter("ignore", category)


def pristine(sandbox: Path) -> Path:
    """The untouched copy of the sandbox (made once, beside it)."""
    return sandbox.parent / f"{sandbox.name}-pristine"


def restore(sandbox: Path, changed: Iterable[str]) -> None:
    """Put the sandbox back as it was: changed files restored, new ones (outputs) removed."""
    clean = pristine(sandbox)
    for rel in changed:
        target, source = sandbox / rel, clean / rel
        if source.is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
        elif target.exists():
            target.unlink()
    for d in sorted((p for p in sandbox.rglob("*") if p.is_dir()), reverse=True):
        if not (clean / d.relative_to(sandbox)).is_dir() and not any(d.iterdir()):
            d.rmdir()


def outputs_of(argv: Sequence[str]) -> list[str]:
    """The values of --out and --json in `argv` (what the command may write)."""
    found = []
    for i, token in enumerate(argv):
        flag, sep, value = token.partition("=")
        if flag in ("--out", "--json"):
            if sep:
                found.append(value)
            elif i + 1 < len(argv):
                found.append(argv[i + 1])
    return found


def _allowed(sandbox: Path, outputs: Iterable[str]) -> list[Path]:
    return [(sandbox / o).resolve() for o in outputs]


def _under(path: Path, target: Path) -> bool:
    p = path.resolve()
    return p == target or target in p.parents


def check_api(call: Callable[[], object], names: Sequence[str]) -> str:
    """Call the Python API: it returns, or raises InvalidInputError whose message names one of
    `names` (the arguments given); anything else is a crash. Returns "ok" or "refused"."""
    TALLY["tried"] += 1
    try:
        call()
    except InvalidInputError as exc:
        if not any(n in str(exc) for n in names):
            TALLY["crashes"] += 1
            raise AssertionError(f"message names none of {list(names)}: {exc}") from None
        TALLY["refused"] += 1
        return "refused"
    except WorkReached:
        pass
    except Exception:
        TALLY["crashes"] += 1
        raise
    TALLY["accepted"] += 1
    return "ok"
