"""The stage cache of `reproduce` and the ablation: an artefact per stage under a name that
carries the hash of its inputs (configuration, the normalised code it runs and the versions of
the packages that code imports, upstream artefacts), written atomically with a small JSON
beside it recording how long it took; a second run reuses it.

A stage is declared as data (`Stage`: its name, the inputs that key it, how it computes its
artefact) and run by a `StageRunner` against the cache (`cached_stage`), which keeps the
artefacts by stage name in the run's context and records the seconds and the reused stages
(`StageRun`); `run_stages` runs a declared list in order.
"""

from __future__ import annotations

import ast
import hashlib
import json
import logging
import platform
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from importlib import metadata, resources
from pathlib import Path
from typing import Generic, Protocol, TypeVar

from tubempc.errors import InvalidInputError
from tubempc.experiments.artifacts import json_writer, write_all_atomic

STAGE_MODULES = ("tubempc.training.dataset", "tubempc.training.pipeline",
                 "tubempc.sim.closed_loop", "tubempc.control")  # what the main stages run
ROOT = Path(str(resources.files("tubempc")))
log = logging.getLogger(__name__)


def code_fingerprint(*modules: str, root: Path = ROOT) -> str:
    """SHA-256 of what a stage runs: the normalised code of `modules` (default
    `STAGE_MODULES`) and of every tubempc module they reach, transitively (imports anywhere
    in a module, and module names in strings: the registries import optional plants by name),
    with the versions of Python and of the third-party distributions those modules import.
    Normalised: the syntax tree without docstrings, so comments, docstrings and layout do not
    change a key; code does."""
    seen: dict[str, Path] = {}
    third_party: set[str] = set()
    todo = list(modules or STAGE_MODULES)
    while todo:
        name = todo.pop()
        path = _module_file(name, root)
        if name in seen or path is None:
            continue
        seen[name] = path
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for target in _imported(tree, name, path.name == "__init__.py"):
            top = target.split(".")[0]
            if top == "tubempc":
                parts = target.split(".")
                todo += [".".join(parts[:i]) for i in range(2, len(parts) + 1)]
            elif top not in sys.stdlib_module_names:
                third_party.add(top)
    h = hashlib.sha256()
    for name in sorted(seen):
        h.update(name.encode())
        h.update(_normalised(ast.parse(seen[name].read_text(encoding="utf-8"))).encode())
    dists = metadata.packages_distributions()
    deps = {"python": platform.python_version()}
    for top in sorted(third_party):
        for dist in dists.get(top, [top]):
            try:
                deps[dist] = metadata.version(dist)
            except metadata.PackageNotFoundError:
                deps[dist] = "not installed"
    h.update(json.dumps(deps, sort_keys=True).encode())
    return h.hexdigest()


def _module_file(name: str, root: Path) -> Path | None:
    """The source file of tubempc module `name` under `root` (None: not a module there)."""
    rel = Path(*name.split(".")[1:])
    for candidate in (root / rel.with_suffix(".py"), root / rel / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imported(tree: ast.Module, name: str, package: bool) -> set[str]:
    """Absolute names of what `tree` (module `name`) imports, and of the names `from m import
    x` may bring as submodules (m.x), and of tubempc module names written in strings."""
    out: set[str] = set()
    base = name.split(".") if package else name.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            parent = (node.module or "") if node.level == 0 else ".".join(
                [*base[:len(base) - node.level + 1], *([node.module] if node.module else [])])
            out.add(parent)
            out.update(f"{parent}.{a.name}" for a in node.names)
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str)
              and node.value.startswith("tubempc.")
              and all(p.isidentifier() for p in node.value.split("."))):
            out.add(node.value)
    return out


def _normalised(tree: ast.Module) -> str:
    """The syntax tree of a module without its docstrings, as text."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, annotate_fields=False, include_attributes=False)


def stage_key(*parts: object) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def cached_stage(folder: Path, name: str, key: str, suffix: str, compute: Callable[[str], object],
           force: bool) -> tuple[Path, float, bool]:
    """Run `compute(tmp_path)` unless folder/name-key.suffix exists; (path, seconds, cached).
    A reused artefact must still have the SHA-256 its record holds: a truncated or altered
    one is refused by name (InvalidInputError), with the hint to redo it (`--force`)."""
    path = folder / f"{name}-{key[:16]}{suffix}"
    record = folder / f"{name}-{key[:16]}.stage.json"
    if path.exists() and record.exists() and not force:
        return path, _reused_seconds(path, record), True
    t0 = time.perf_counter()
    write_all_atomic({path: compute})
    seconds = time.perf_counter() - t0
    write_all_atomic({record: json_writer({"stage": name, "key": key, "seconds": seconds,
                                           "sha256": file_hash(path)})})
    return path, seconds, False


def _reused_seconds(path: Path, record: Path) -> float:
    """The recorded compute time of a cached artefact, after checking the record and the
    artefact's hash (records written before hashes were kept are trusted)."""
    hint = "remove it or rerun with --force"
    try:
        doc = json.loads(record.read_text(encoding="utf-8"))
        seconds = float(doc["seconds"])
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise InvalidInputError(f"stage record {str(record)!r}: corrupt ({type(exc).__name__}); "
                                f"{hint}") from None
    expected = doc.get("sha256")
    if expected is not None and file_hash(path) != expected:
        raise InvalidInputError(f"stage file {str(path)!r}: truncated or altered since it was "
                                f"written (hash differs); {hint}")
    return seconds


class StageContext(Protocol):
    """What a run of stages reads besides each stage's own inputs: the folder of the artefacts,
    whether to redo them, and the artefacts of the stages run so far by stage name (the runner
    fills it; a stage's key and compute read their upstream artefacts there)."""

    @property
    def folder(self) -> Path: ...

    @property
    def force(self) -> bool: ...

    @property
    def artefacts(self) -> dict[str, Path]: ...


C = TypeVar("C", bound=StageContext)


@dataclass(frozen=True)
class Stage(Generic[C]):
    """One cached stage: its artefact is folder/name-KEY.suffix, KEY the hash of what `key`
    returns (exactly the inputs that key it: configuration, code, upstream artefacts' hashes);
    `compute(ctx, tmp)` writes it to the temporary path `tmp`."""

    name: str
    suffix: str  # of the artefact, e.g. ".npz"
    key: Callable[[C], tuple[object, ...]]  # the arguments of `stage_key`
    compute: Callable[[C, str], object]
    kind: str = ""  # what `StageRun` records it under (several stages may share one); "": name
    title: str = ""  # logged before it runs (users read them: "stage 1/6: collect ...")
    after: Callable[[C], None] | None = None  # once its artefact is there, computed or reused

    @property
    def recorded_as(self) -> str:
        return self.kind or self.name


@dataclass(frozen=True)
class StageRun:
    """What a run of stages did: the artefact of each stage by name (a name run with several
    keys: the last), the seconds per kind in the order they first ran (a reused stage: the
    seconds it took when computed) and the kinds of which a stage was reused."""

    paths: Mapping[str, Path] = field(default_factory=dict)
    seconds: Mapping[str, float] = field(default_factory=dict)
    cached: frozenset[str] = frozenset()

    def prefixed(self, prefix: str) -> StageRun:
        """The same run with `prefix` before every kind (the ablation's in the reproduction's
        record: `ablation-train`)."""
        return StageRun(self.paths, {f"{prefix}{k}": s for k, s in self.seconds.items()},
                        frozenset(f"{prefix}{k}" for k in self.cached))

    def merged(self, later: StageRun) -> StageRun:
        """This run followed by `later` (seconds of a kind in both are added)."""
        seconds = dict(self.seconds)
        for k, s in later.seconds.items():
            seconds[k] = seconds.get(k, 0.0) + s
        return StageRun({**self.paths, **later.paths}, seconds, self.cached | later.cached)


class StageRunner:
    """Runs stages against the cache, each (name, key) once per runner (so `force` redoes a
    stage once, not at every use), and records what it did (`record`). `announce`: log each
    stage's title and whether it was computed or reused."""

    def __init__(self, *, announce: bool = True) -> None:
        self.announce = announce
        self._done: dict[tuple[str, str], Path] = {}
        self._paths: dict[str, Path] = {}
        self._seconds: dict[str, float] = {}
        self._cached: set[str] = set()

    def run(self, stage: Stage[C], ctx: C) -> Path:
        """The artefact of `stage`: computed, or reused from the cache (or from this runner);
        also put in `ctx.artefacts` under the stage's name."""
        key = stage_key(*stage.key(ctx))
        done = self._done.get((stage.name, key))
        if done is not None:
            self._paths[stage.name] = ctx.artefacts[stage.name] = done
            return done
        if self.announce and stage.title:
            log.info("%s", stage.title)
        path, seconds, cached = cached_stage(ctx.folder, stage.name, key, stage.suffix,
                                             lambda tmp: stage.compute(ctx, tmp), ctx.force)
        self._done[(stage.name, key)] = self._paths[stage.name] = path
        ctx.artefacts[stage.name] = path
        self._note(stage.recorded_as, seconds, cached)
        if stage.after is not None:
            stage.after(ctx)
        return path

    def _note(self, kind: str, seconds: float, cached: bool) -> None:
        """Record a stage of `kind` that took `seconds` (`cached`: reused; its seconds are the
        original run's)."""
        self._seconds[kind] = self._seconds.get(kind, 0.0) + seconds
        if cached:
            self._cached.add(kind)
        if not self.announce:
            return
        if cached:  # its seconds are the original run's, not now's
            log.info("stage %s: up to date (reused; it took %.1f s when computed)", kind,
                     seconds)
        else:
            log.info("stage %s: done (%.1f s)", kind, seconds)

    def record(self) -> StageRun:
        """What this runner has done so far."""
        return StageRun(dict(self._paths), dict(self._seconds), frozenset(self._cached))


def run_stages(stages: Iterable[Stage[C]], ctx: C, runner: StageRunner | None = None
               ) -> StageRun:
    """Run `stages` in order (each may read the artefacts of those before it in
    `ctx.artefacts`); what `runner` (default: a new one) has done."""
    runner = StageRunner() if runner is None else runner
    for stage in stages:
        runner.run(stage, ctx)
    return runner.record()


def versions() -> dict[str, str]:
    """Versions of the code and its numerical dependencies (recorded in results.json)."""
    out = {"python": platform.python_version()}
    for dist in ("tubempc", "numpy", "scipy", "daqp", "numba", "torch", "safetensors",
                 "commonroad-vehicle-models"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out
