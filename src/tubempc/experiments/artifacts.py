"""Writing result files atomically: a reader never sees a half-written file."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from tubempc.errors import InvalidInputError


def writable_dir(path: str | os.PathLike[str], name: str = "--out") -> Path:
    """Create `path` if needed and check it is a writable directory."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError(f"{name}: cannot create folder {str(p)!r}: {exc.strerror}") from exc
    if not p.is_dir() or not os.access(p, os.W_OK):
        raise InvalidInputError(f"{name}: folder {str(p)!r} is not writable")
    return p


def write_atomic(path: str | os.PathLike[str], write: Callable[[str], None]) -> None:
    """Call `write(tmp_path)` on a temporary file beside `path`, then rename it into place."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".part")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | os.PathLike[str], obj: object) -> None:
    """JSON with indentation, atomically."""
    def _write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=2, sort_keys=False)
            fh.write("\n")
    write_atomic(path, _write)
