"""Typed exceptions shared by the package; the CLI maps `InvalidInputError` to exit code 2."""

import os
from typing import Any, cast, overload


class InvalidInputError(ValueError):
    """A parameter, file or command-line value is invalid; the message names it."""


class NumericalError(RuntimeError):
    """A simulation produced a non-finite state or could not continue."""


def require(condition: bool, name: str, message: str) -> None:
    """Raise `InvalidInputError` naming `name` unless `condition` holds."""
    if not condition:
        raise InvalidInputError(f"{name}: {message}")


@overload
def plain(value: float) -> float: ...
@overload
def plain(value: object) -> object: ...
def plain(value: object) -> object:
    """`value` as a Python scalar when it is a NumPy scalar or 0-d array (np.int64(90) -> 90,
    np.float32(0.9) -> 0.9, np.bool_(True) -> True); anything else unchanged. Applied where the
    Python API takes numbers, so that a NumPy number is as valid as a Python one. A float32 or
    float16 becomes the shortest decimal that reads back to it (what the user wrote), not its
    binary expansion (0.8999999761581421)."""
    if type(value).__module__ != "numpy" or getattr(value, "ndim", None) != 0:
        return value
    scalar: Any = value  # a NumPy scalar or 0-d array (NumPy is not imported here)
    item = scalar.item()
    if isinstance(item, float) and scalar.dtype.itemsize < 8:
        return float(str(scalar[()]))
    return item


def check_path(value: object, name: str) -> str:
    """Validate a file name given to the Python API (a str or os.PathLike), as a str."""
    require(isinstance(value, str | os.PathLike), name,
            f"must be a file name (str or path), got {value!r}")
    return os.fspath(cast("str | os.PathLike[str]", value))  # its type checked just above
