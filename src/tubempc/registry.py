"""One registry type for everything found by name: controllers, plants and scenarios.

`Registry[T]` maps names to factories of `T`, and every kind has one instance:
`control.interface.CONTROLLERS`, `sim.plants.PLANTS`, `sim.scenarios.SCENARIOS`. The methods
are the same for the three:

- `register(name, factory, summary)` adds a name (non-empty, without ':', not taken);
- `make(name, *args, **options)` builds one (`factory(*args, **options)`, NumPy numbers among
  the options made Python ones); a kind that takes a user's `module:factory` in place of a
  name (controllers, plants) imports the module on demand and checks what the factory returns;
- `names()` lists them sorted (iterating the registry: in registration order), and
  `summary(name)` says one line about one.

Every refusal is an `InvalidInputError` starting with the kind ("controller: unknown 'x';
known: a, b"), so the same mistake reads the same for the three. The modules bind the names
their callers use to these methods (`make_controller = CONTROLLERS.make`, `make_plant`,
`get_scenario`, `register_controller`, ...; see each module's docstring).
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from tubempc.errors import InvalidInputError, plain

T = TypeVar("T")


@dataclass(frozen=True)
class Entry(Generic[T]):
    """A registered name: its factory, one line about it, and for a preset the registered
    name it configures and the options it fixes (`control.interface.register_preset`)."""

    factory: Callable[..., T]
    summary: str = ""
    base: str | None = None  # a preset: the registered name it configures
    options: tuple[tuple[str, object], ...] = ()  # ... and the options it fixes


@dataclass(frozen=True, eq=False)
class Registry(Generic[T]):
    """Factories of `T` by name, for the kind `kind` ("controller", "plant", "scenario": the
    first word of every message). `members`: what a user's `module:factory` must return (the
    protocol's attributes); None: the kind takes registered names only."""

    kind: str
    members: tuple[str, ...] | None = None
    _entries: dict[str, Entry[T]] = field(default_factory=dict, init=False, repr=False)

    def register(self, name: str, entry_or_factory: Entry[T] | Callable[..., T],
                 summary: str = "") -> None:
        """Make `make(name, *args, **options)` call `factory(*args, **options)` (an `Entry`
        carries its own summary)."""
        if not isinstance(name, str) or not name or ":" in name:
            raise InvalidInputError(f"{self.kind}: name must be a non-empty string without "
                                    f"':', got {name!r}")
        if isinstance(entry_or_factory, Entry):
            if summary:
                raise InvalidInputError(f"{self.kind}: summary for {name!r} given beside an "
                                        "Entry (the entry has its own)")
            entry = entry_or_factory
        else:
            entry = Entry(entry_or_factory, summary)
        if not callable(entry.factory):
            raise InvalidInputError(f"{self.kind}: factory for {name!r} must be callable, "
                                    f"got {entry.factory!r}")
        if not isinstance(entry.summary, str):
            raise InvalidInputError(f"{self.kind}: summary for {name!r} must be a string, "
                                    f"got {entry.summary!r}")
        if name in self._entries:
            raise InvalidInputError(f"{self.kind}: {name!r} is already registered")
        self._entries[name] = entry

    def make(self, name: str, *args: object, **options: object) -> T:
        """A new `T` from the factory registered as `name` (or, for a kind with `members`, from
        the user's factory `module:function`), called with `args` and `options`."""
        if not isinstance(name, str):
            raise InvalidInputError(f"{self.kind}: must be a name (str), got {name!r}")
        options = {key: plain(value) for key, value in options.items()}
        if ":" in name and self.members is not None:
            made: T = _call_factory(name, self.kind, self.members, *args, **options)
            return made
        return self.entry(name).factory(*args, **options)

    def entry(self, name: str) -> Entry[T]:
        """The entry registered as `name`; an unknown name is refused naming the known ones."""
        if not isinstance(name, str) or name not in self._entries:
            spec = "" if self.members is None else " (or module:factory)"
            raise InvalidInputError(f"{self.kind}: unknown {name!r}; known: "
                                    f"{', '.join(self.names())}{spec}")
        return self._entries[name]

    def names(self) -> list[str]:
        """The registered names, sorted."""
        return sorted(self._entries)

    def summary(self, name: str) -> str:
        """One line about the registered `name`; a preset also says what it fixes."""
        entry = self.entry(name)
        if entry.base is None:
            return entry.summary
        fixed = ", ".join(f"{k}={v!r}" for k, v in entry.options)
        return f"{entry.summary} (preset: {entry.base} with {fixed})"

    def base(self, name: str) -> str:
        """The registered name a preset configures; `name` itself otherwise (also for a name
        that is not registered)."""
        entry = self._entries.get(name)
        return name if entry is None or entry.base is None else entry.base

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        """The registered names in registration order."""
        return iter(list(self._entries))


def load_factory(spec: str, what: str) -> Callable[..., Any]:
    """The callable `function` of `module` named by "module:function" (a user's controller or
    plant), the current directory first on the import path (as uvicorn and gunicorn do); an
    unimportable module or a missing or non-callable attribute is refused by name."""
    module, _, attribute = spec.partition(":")
    if not module or not attribute:
        raise InvalidInputError(f"{what}: {spec!r} is not of the form module:factory")
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        imported = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise InvalidInputError(f"{what}: cannot import {module!r} ({exc})") from None
    except Exception as exc:  # the user's module raised (SyntaxError included): their line
        first = (str(exc).strip().splitlines() or [""])[0]
        raise InvalidInputError(f"{what}: importing module {module!r} failed: "
                                f"{type(exc).__name__}: {first} (-v shows the traceback)"
                                ) from exc
    try:
        factory = getattr(imported, attribute)
    except AttributeError:
        raise InvalidInputError(f"{what}: module {module!r} has no {attribute!r}") from None
    if not callable(factory):
        raise InvalidInputError(f"{what}: {spec!r} is not callable")
    return factory


def _call_factory(spec: str, what: str, members: tuple[str, ...], *args: object,
                 **options: object) -> Any:
    """The object a user's "module:function" `spec` makes from the arguments; a factory
    that does not take them (TypeError) or returns something without the protocol's
    `members` is refused naming `spec`."""
    factory = load_factory(spec, what)
    try:
        made = factory(*args, **options)
    except TypeError as exc:
        raise InvalidInputError(f"{what}: {spec!r} cannot be called with "
                                f"{sorted(options) or 'these arguments'} ({exc})") from None
    missing = [m for m in members if not hasattr(made, m)]
    if missing:
        raise InvalidInputError(f"{what}: {spec!r} returned a {type(made).__name__}, not a "
                                f"{what} (it has no {', '.join(missing)})")
    return made
