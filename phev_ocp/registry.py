"""Small name -> class registries that YAML files and CLI flags can name."""
from __future__ import annotations

from typing import Any, Callable, Generic, Mapping, Protocol, TypeVar, runtime_checkable

from .errors import InputError

T = TypeVar("T")


@runtime_checkable
class SolverMethod(Protocol):
    """What ``method:`` in a solver preset names: built from the preset's options (bad options
    raise :class:`InputError`), then ``solve(problem) -> Result``, which never raises on a solver
    failure (the Result's status says it).  ``from_options`` is a classmethod."""

    @classmethod
    def from_options(cls, options: Mapping[str, Any], source: str = "<preset>") -> "SolverMethod": ...

    def solve(self, problem) -> Any: ...


class Registry(Generic[T]):
    """A named collection; a wrong name raises InputError listing the valid ones.

    Parameters
    ----------
    kind : str
        What the entries are ("solver method", "controller", ...), used in messages.
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, T] = {}

    def register(self, name: str) -> Callable[[T], T]:
        def deco(obj: T) -> T:
            if name in self._entries:
                raise ValueError(f"{self.kind} {name!r} registered twice")
            self._entries[name] = obj
            return obj
        return deco

    def get(self, name: str, source: str | None = None, field: str | None = None) -> T:
        if name not in self._entries:
            raise InputError(source or self.kind, field or self.kind, name,
                             f"one of {', '.join(sorted(self._entries))}")
        return self._entries[name]

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: str) -> bool:
        return name in self._entries


#: Solver methods (``method:`` in a ``solvers/*.yaml`` preset) -> a :class:`SolverMethod` class.
SOLVERS: Registry = Registry("solver method")
#: Controllers (``--strategy``) -> a class implementing :class:`phev_ocp.controllers.base.Controller`
#: (``reset(state)``, ``step(state, preview) -> Action``, ``prepare(run, options)``).
CONTROLLERS: Registry = Registry("strategy")
#: ``phev-ocp reproduce TARGET`` -> function(args) -> int
REPRODUCE: Registry = Registry("reproduce target")
#: ``phev-ocp bench TARGET`` -> function(args) -> dict (JSON-able)
BENCH: Registry = Registry("bench target")
#: ``phev-ocp NAME ...`` sub-commands beyond the built-in ones -> a :class:`Command`
COMMANDS: Registry = Registry("command")


@runtime_checkable
class Command(Protocol):
    """A sub-command that a module of :mod:`phev_ocp.commands` adds to ``phev-ocp``.

    The module must import quickly (the parser imports it on every start): heavy imports belong
    inside ``run``.  ``run`` returns the exit code; bad input raises :class:`InputError`.
    """

    help: str

    def add_arguments(self, parser) -> None: ...

    def run(self, args) -> int: ...


def load_commands() -> None:
    """Import every module of :mod:`phev_ocp.commands` (each registers its sub-commands)."""
    import importlib
    import pkgutil

    from . import commands

    for mod in pkgutil.iter_modules(commands.__path__):
        importlib.import_module(f"{commands.__name__}.{mod.name}")


def load_plugins() -> None:
    """Import every module that registers entries (methods, controllers, studies)."""
    import importlib
    import pkgutil

    from . import controllers, methods, studies

    for pkg in (methods, controllers, studies):
        for mod in pkgutil.iter_modules(pkg.__path__):
            importlib.import_module(f"{pkg.__name__}.{mod.name}")
