"""Typed exceptions shared by the package; the CLI maps `InvalidInputError` to exit code 2."""


class InvalidInputError(ValueError):
    """A parameter, file or command-line value is invalid; the message names it."""


class NumericalError(RuntimeError):
    """A simulation produced a non-finite state or could not continue."""


def require(condition: bool, name: str, message: str) -> None:
    """Raise `InvalidInputError` naming `name` unless `condition` holds."""
    if not condition:
        raise InvalidInputError(f"{name}: {message}")
