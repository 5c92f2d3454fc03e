"""Writing result files atomically: a reader never sees a half-written file."""

from __future__ import annotations

import json
import math
import os
import tempfile
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tubempc.errors import InvalidInputError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

_UMASK = os.umask(0)
os.umask(_UMASK)  # read the process umask (there is no getter)
PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # the installed package: never written


def _refuse_inside_package(p: Path, name: str, path: str | os.PathLike[str]) -> None:
    if p == PACKAGE_ROOT or PACKAGE_ROOT in p.parents:
        raise InvalidInputError(f"{name}: {str(path)!r} is inside the installed tubempc "
                                "package, whose files no command replaces; write elsewhere")


def check_output_dir(path: str | os.PathLike[str], name: str = "--out") -> Path:
    """Check, without creating anything, that `path` is or can become a writable folder
    outside the installed package."""
    p = Path(path).resolve()
    _refuse_inside_package(p, name, path)
    existing = next(q for q in (p, *p.parents) if q.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise InvalidInputError(f"{name}: cannot write folder {str(path)!r}")
    return p


def check_output_file(path: str | os.PathLike[str], name: str,
                      inputs: Sequence[str | os.PathLike[str] | None] = (),
                      force: bool | None = None) -> Path:
    """Check, without creating anything, that `path` can be written as a file: not a folder,
    not an existing non-regular file (a device node is never replaced), outside the installed
    package, none of the command's `inputs` (an input is never overwritten by an output), and,
    unless `force` is None (a result that may be rewritten) or True, not an existing file."""
    p = Path(path).resolve()
    _refuse_inside_package(p, name, path)
    if p.is_dir():
        raise InvalidInputError(f"{name}: {str(path)!r} is a folder, not a file")
    if p.exists() and not p.is_file():
        raise InvalidInputError(f"{name}: {str(path)!r} exists and is not a regular file")
    for source in inputs:
        if source is not None and Path(source).resolve() == p:
            raise InvalidInputError(f"{name}: {str(path)!r} is also an input of this command; "
                                    "write elsewhere")
    if force is False and p.exists():
        raise InvalidInputError(f"{name}: {str(path)!r} exists; pass --force to replace it")
    check_output_dir(p.parent, name)
    return p


def read_toml(path: str | os.PathLike[str], source: str) -> dict[str, Any]:
    """A TOML document; a missing or invalid file is refused naming `source`."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InvalidInputError(f"{source}: no such file") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{source}: not valid TOML ({exc})") from None


def write_all_atomic(files: Mapping[Path, Callable[[str], object]]) -> None:
    """Write every file to a temporary name first, then rename them all into place: a failure
    while writing touches no target (the renames themselves are not one transaction)."""
    tmps: dict[Path, str] = {}
    try:
        for target, write in files.items():
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.",
                                       suffix=".part")
            os.close(fd)
            os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp's 0600 would survive the rename
            tmps[target] = tmp
            write(tmp)
        for target, tmp in tmps.items():
            os.replace(tmp, target)
    finally:
        for tmp in tmps.values():
            if os.path.exists(tmp):
                os.unlink(tmp)


def remove_stale(folder: Path, pattern: str, keep: Iterable[Path]) -> list[Path]:
    """Delete the files of `folder` matching `pattern` that are not in `keep` (the figures of
    an earlier run with another configuration, which would sit beside the new report as if
    they were its own); returns them."""
    kept = {Path(p).resolve() for p in keep}
    stale = sorted(p for p in folder.glob(pattern) if p.is_file() and p.resolve() not in kept)
    for p in stale:
        p.unlink()
    return stale


def json_safe(obj: object) -> object:
    """`obj` with every non-finite float replaced by None (JSON has no NaN or infinity)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def json_writer(obj: object) -> Callable[[str], None]:
    """A writer for `write_all_atomic`: indented, strictly valid JSON (NaN -> null)."""
    def _write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(json_safe(obj), fh, indent=2, sort_keys=False, allow_nan=False)
            fh.write("\n")
    return _write


def png_writer(fig: Figure, dpi: int) -> Callable[[str], None]:
    """A writer for `write_all_atomic`: `fig` as a PNG at `dpi` (a typed stand-in for
    `lambda tmp, fig=fig: fig.savefig(tmp, dpi=dpi, format="png")`)."""
    def _write(tmp: str) -> None:
        fig.savefig(tmp, dpi=dpi, format="png")
    return _write

