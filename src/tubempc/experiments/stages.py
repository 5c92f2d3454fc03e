"""The stage cache of `reproduce` and the ablation: an artefact per stage under a name that
carries the hash of its inputs (configuration, the normalised code it runs and the versions of
the packages that code imports, upstream artefacts), written atomically with a small JSON
beside it recording how long it took; a second run reuses it.
"""

from __future__ import annotations

import ast
import hashlib
import json
import platform
import sys
import time
from collections.abc import Callable
from importlib import metadata, resources
from pathlib import Path

from tubempc.errors import InvalidInputError
from tubempc.experiments.artifacts import json_writer, write_all_atomic

STAGE_MODULES = ("tubempc.training.dataset", "tubempc.training.pipeline",
                 "tubempc.sim.closed_loop", "tubempc.control")  # what the main stages run
ROOT = Path(str(resources.files("tubempc")))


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
