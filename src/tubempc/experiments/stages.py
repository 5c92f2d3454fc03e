"""The stage cache of `reproduce` and the ablation: an artefact per stage under a name that
carries the hash of its inputs (configuration, code, upstream artefacts), written atomically
with a small JSON beside it recording how long it took; a second run reuses it.
"""

from __future__ import annotations

import hashlib
import json
import platform
import time
from collections.abc import Callable
from importlib import metadata, resources
from pathlib import Path

from tubempc.errors import InvalidInputError
from tubempc.experiments.artifacts import json_writer, write_all_atomic

KEYED_DEPENDENCIES = ("numpy", "scipy", "daqp", "numba", "torch", "safetensors")


def code_fingerprint() -> str:
    """SHA-256 of the package's source files outside `experiments/` (reporting, plotting and
    the CLI do not change an artefact) and of the numerical dependencies' versions: any change
    there redoes every stage."""
    h = hashlib.sha256()
    root = Path(str(resources.files("tubempc")))
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(root)
        if rel.parts[0] != "experiments":
            h.update(str(rel).encode())
            h.update(p.read_bytes())
    deps = versions()
    h.update(json.dumps({k: deps[k] for k in KEYED_DEPENDENCIES}).encode())
    return h.hexdigest()


def stage_key(*parts: object) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def cached_stage(folder: Path, name: str, key: str, suffix: str, compute: Callable[[str], None],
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
    """Versions of the code and its numerical dependencies."""
    out = {"python": platform.python_version()}
    for dist in ("tubempc", "numpy", "scipy", "daqp", "numba", "torch", "safetensors"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out
