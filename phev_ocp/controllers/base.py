"""The controller protocol, the preview it sees, and option validation.

Every controller registered in :data:`phev_ocp.registry.CONTROLLERS` is a class built as
``cls(params=None, options=None, source="options")`` (build time: models, candidate grid,
option checks) that implements :class:`Controller`: ``reset(initial_state)`` before a run and
``step(state, preview) -> Action`` once per step.  ``state`` is the plant's named state
(:class:`~phev_ocp.plants.base.State`: ``soc``, ``engine_on_prev``, ``gear_prev``, and whatever
more a plant has); ``preview`` the next ``horizon`` steps of external inputs.  What a controller
needs from its own past (a GSD timer, an MPC warm start) it keeps itself, and ``reset`` clears it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from ..errors import InputError
from ..plants.base import Action, State

__all__ = ["Action", "Controller", "Preview", "Run", "Prepared", "State", "build_controller", "model_p_vector",
           "validate_options"]


@dataclass(frozen=True)
class Run:
    """What a closed-loop run is asked for, before any controller exists
    (:func:`phev_ocp.closed_loop.simulate_strategy` builds it from the command line's flags).

    Attributes
    ----------
    params : VehicleParamSet
        The vehicle (with its overrides).
    model : Model
        The plant's model.
    inputs : ExternalInputs
        The cycle's external inputs for ``model``.
    initial : State
        The plant's initial state.
    cycle : str
        The cycle's name or path, as asked.
    param_overrides : mapping
        The vehicle overrides (a controller that solves a problem of its own passes them on).
    """

    params: Any
    model: Any
    inputs: Any
    initial: State
    cycle: str
    param_overrides: Mapping[str, Any]


@dataclass(frozen=True)
class Prepared:
    """A controller ready for a run, and what the run's plant is.  ``controller`` is None when
    it could not be built (a controller that needs an offline solve whose solve failed);
    ``failure`` is then the Result to report."""

    controller: Any
    model: Any
    inputs: Any
    initial: State
    metadata: Mapping[str, Any]
    failure: Any = None


@dataclass(frozen=True)
class Preview:
    """The external inputs a controller sees at step ``k``.

    Attributes
    ----------
    k : int
        Step index (``0 .. N-1``).
    time_s : float
        Time at the start of step ``k``.
    v : ndarray, shape (3, H)
        ``(tau_w_nm, omega_w_radps, omega_w_prev_radps)`` (eq. 33) of steps ``k .. k+H-1``; past
        the end of the cycle the last step is repeated.
    """

    k: int
    time_s: float
    v: np.ndarray

    @classmethod
    def of(cls, inputs, k: int, horizon: int) -> "Preview":
        """Steps ``k .. k+horizon-1`` of ``inputs`` (``ExternalInputs.window``)."""
        return cls(k=k, time_s=float(inputs.time_s[k]), v=inputs.window(k, horizon))

    @property
    def current(self) -> np.ndarray:
        """``v_k``, shape (3,)."""
        return self.v[:, 0]


@runtime_checkable
class Controller(Protocol):
    """What :func:`phev_ocp.closed_loop.simulate` runs.

    Attributes
    ----------
    name : str
        The registered name.
    horizon : int
        ``H``, the steps of preview the controller asks for (1: the current step only).
    dt_s : float
        The control interval; the plant must advance by the same.
    tracks_soc_reference : bool
        Whether the controller follows an option ``soc_reference`` (eq. 41's correction varies it).
    """

    name: str
    horizon: int
    dt_s: float
    tracks_soc_reference: bool

    @classmethod
    def prepare(cls, run: Run, options: Mapping[str, Any], source: str = "options") -> Prepared:
        """Build the controller for ``run`` (and whatever it needs first, e.g. an offline solve)."""
        ...

    def reset(self, initial_state: State) -> None:
        """Forget every earlier run; the next :meth:`step` is step 0 from ``initial_state``."""
        ...

    def step(self, state: State, preview: Preview) -> Action:
        """Decide the controls of step ``preview.k`` from the plant's ``state``."""
        ...


# ------------------------------------------------------------------------------------------
def _kind_ok(value, kind) -> bool:
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(float(value))
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is bool:
        return isinstance(value, bool)
    if kind is dict:
        return isinstance(value, Mapping)
    if isinstance(kind, tuple):  # allowed string values
        return value in kind
    return isinstance(value, kind)


def validate_options(source: str, name: str, options: Mapping[str, Any] | None,
                     spec: Mapping[str, tuple]) -> dict[str, Any]:
    """Check controller options against ``spec`` and fill defaults.

    ``spec`` maps option name -> ``(default, kind, description, check)``; ``kind`` is a type
    or a tuple of allowed strings, ``check`` an optional predicate on the converted value.
    An unknown option or a bad value raises :class:`InputError` naming it.
    """
    opts = dict(options or {})
    out = {}
    for key in opts:
        if key not in spec:
            raise InputError(source, f"{name}.{key}", opts[key],
                             "unknown option; allowed: " + ", ".join(sorted(spec)))
    for key, (default, kind, desc, check) in spec.items():
        if key not in opts:
            out[key] = default
            continue
        val = opts[key]
        if val is None and default is None:
            out[key] = None
            continue
        if not _kind_ok(val, kind) or (check is not None and not check(val)):
            raise InputError(source, f"{name}.{key}", val, desc)
        out[key] = float(val) if kind is float else val
    return out


def model_p_vector(model, overrides: Mapping[str, Any], source: str, field_name: str) -> np.ndarray:
    """Run-time parameter vector ``p`` of ``model`` with named overrides (e.g. ``rc_scale``)."""
    p = model.default_p()
    names = [e[0] for e in model.signature.p]
    for k, v in (overrides or {}).items():
        if k not in names:
            raise InputError(source, f"{field_name}.{k}", v, "a run-time parameter of the "
                             f"{model.name} model: " + ", ".join(names))
        if not _kind_ok(v, float):
            raise InputError(source, f"{field_name}.{k}", v, "a number")
        p[names.index(k)] = float(v)
    return p


def build_controller(name: str, params=None, options: Mapping[str, Any] | None = None,
                     source: str = "--strategy"):
    """Instantiate the registered controller ``name``.

    Raises
    ------
    InputError
        Unknown name (the message lists the valid ones) or a bad option.
    """
    from ..registry import CONTROLLERS, load_plugins

    load_plugins()
    cls = CONTROLLERS.get(name, source, "strategy")
    return cls(params=params, options=options, source=source)
