"""The plant protocol, its named state and action records, and the log of what a plant reports.

A plant is what a controller's decisions are applied to.  :func:`phev_ocp.closed_loop.simulate`
resets it once, then, at the controller's rate, hands it one :class:`Action` per step and keeps
the :class:`StepReport` it returns in a :class:`PlantLog`; the Result is built from that log
(:func:`phev_ocp.results.result_from_log`), so what is reported is what the plant did, not a
re-simulation through some other model.

States and actions are named records.  Every plant's state has ``soc``, ``engine_on_prev`` and
``gear_prev`` (a controller reads them by name); a plant with more state (a forward model's
speeds, clutch and lag states) extends :class:`~phev_ocp.models.encoding.State` with more fields.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from ..models.encoding import State

__all__ = ["Action", "Packer", "Plant", "PlantInfo", "PlantLog", "REPORTED", "State", "StepReport"]

#: What every plant reports for every step (name, unit, meaning); a plant may report more.
REPORTED = (
    ("time_s", "s", "start of the step"),
    ("speed_mps", "m/s", "mean vehicle speed over the step"),
    ("wheel_torque_nm", "N m", "wheel torque over the step"),
    ("soc", "-", "SoC at the start of the step"),
    ("soc_next", "-", "SoC at the end of the step"),
    ("tau_eR_nm", "N m", "engine torque reference applied"),
    ("engine_on", "-", "engine status applied"),
    ("gear", "-", "gear applied (1-based)"),
    ("tau_e_nm", "N m", "delivered engine torque"),
    ("tau_mg_nm", "N m", "M/G torque"),
    ("omega_e_radps", "rad/s", "engine speed"),
    ("omega_mg_radps", "rad/s", "M/G speed"),
    ("p_batt_w", "W", "battery terminal power, > 0 discharging"),
    ("fuel_kg", "kg", "fuel burnt in the step"),
    ("brake_power_w", "W", "mechanical brake power"),
    ("p_dyn_loss_w", "W", "transient power loss"),
    ("r_c", "-", "engine torque reduction coefficient"),
    ("saturated", "-", "1 where the cycle's demand was cut at the powertrain limit"),
)
REPORTED_NAMES = tuple(r[0] for r in REPORTED)


@dataclass(frozen=True)
class Action:
    """One step's decision: what the plant applies, and the controller's account of it.

    Attributes
    ----------
    tau_eR_nm : float
        Engine torque reference.
    engine_on : int
        Engine status (0/1).
    gear : int
        1-based gear.
    cost : float
        Value of the controller's minimised cost (eq. 8/10 in kg/s, eq. 9 in W); plants ignore it.
    mode : str
        How the controller decided (``"ecms"``, ``"electric"``, ``"fallback"`` ...); plants ignore it.
    info : dict
        Controller diagnostics; plants ignore them.
    """

    tau_eR_nm: float
    engine_on: int
    gear: int
    cost: float = 0.0
    mode: str = ""
    info: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StepReport:
    """What a plant reports for one step.

    Attributes
    ----------
    state : State
        The plant's state at the end of the step (the start of the next).
    values : dict of str -> float
        The named quantities of ``REPORTED`` (and any more the plant has).
    margins : ndarray, shape (len(PlantInfo.margin_names),)
        The plant's bound margins (>= 0 where a bound holds); a violated bound is recorded, not
        hidden.
    """

    state: State
    values: Mapping[str, float]
    margins: np.ndarray


@dataclass(frozen=True)
class PlantInfo:
    """What a plant says about itself and the cycle it runs.

    Attributes
    ----------
    name : str
        The plant's name (the Result's ``model``), e.g. ``"ext-bwd"``.
    cycle : str
        The cycle's name.
    dt_s : float
        The control interval: one :meth:`Plant.advance` covers this long.
    n_steps : int
        Steps in the cycle.
    margin_names : tuple of str
        Names of the rows of :attr:`StepReport.margins`.
    previous_mode_known : bool
        Whether the plant's state holds the mode applied before step 0, so that an engine start
        or a shift at step 0 counts.  A plant without it (BWD) counts its cycle as starting with
        the engine off and in the first gear it applies.
    fuel_density_kg_per_l : float
    speed_deficit_kmh : float
        Largest lag of the achieved speed behind the cycle.
    worst_deficit_step : int
        The step where that lag occurs.
    speed_deficit_tol_kmh : float
        The largest lag with which a run is still ``ok``.
    notices : tuple of str
        What the plant noticed about the cycle (saturated demand ...).
    """

    name: str
    cycle: str
    dt_s: float
    n_steps: int
    margin_names: tuple[str, ...]
    previous_mode_known: bool
    fuel_density_kg_per_l: float
    speed_deficit_kmh: float = 0.0
    notices: tuple[str, ...] = ()
    worst_deficit_step: int = 0
    speed_deficit_tol_kmh: float = float("inf")


@runtime_checkable
class Plant(Protocol):
    """What :func:`phev_ocp.closed_loop.simulate` drives.

    ``inputs`` are the cycle's external inputs (``ExternalInputs``: ``v``, ``time_s``,
    ``window(k, H)``), the source of every controller's preview.
    """

    info: PlantInfo
    inputs: Any

    def reset(self, initial_state: State) -> State:
        """Validate ``initial_state`` and return the plant's state at the start of step 0."""
        ...

    def advance(self, state: State, action: Action, k: int) -> StepReport:
        """Apply ``action`` over step ``k`` from ``state``; report what happened."""
        ...


class PlantLog:
    """The reports of one run, step by step (:meth:`append`) or in batches (:meth:`extend`).

    Parameters
    ----------
    info : PlantInfo
        The plant's description.
    initial_state : State
        The state at the start of step 0.
    """

    def __init__(self, info: PlantInfo, initial_state: State):
        self.info = info
        self.initial_state = initial_state
        self.final_state = initial_state
        self._values: dict[str, list] = {}
        self._margins: list = []

    @property
    def n_steps(self) -> int:
        return len(self._margins)

    def append(self, report: StepReport) -> None:
        """Keep one step's report; its state becomes the log's final state."""
        for name, val in report.values.items():
            self._values.setdefault(name, []).append(val)
        self._margins.append(report.margins)
        self.final_state = report.state

    def extend(self, values: Mapping[str, np.ndarray], margins: np.ndarray, final_state: State) -> None:
        """Keep a batch of steps: ``values`` are columns (one entry per step), ``margins`` is
        ``(n_margins, n)``."""
        for name, col in values.items():
            self._values.setdefault(name, []).extend(np.asarray(col).ravel().tolist())
        self._margins.extend(np.asarray(margins, dtype=float).T)
        self.final_state = final_state

    def column(self, name: str) -> np.ndarray:
        """One reported quantity over the run."""
        if name not in self._values:
            raise KeyError(f"the {self.info.name} plant reports no {name!r}; it reports "
                           + ", ".join(sorted(self._values)))
        return np.asarray(self._values[name])

    def columns(self) -> dict[str, np.ndarray]:
        """Every reported quantity over the run."""
        return {name: np.asarray(v) for name, v in self._values.items()}

    @property
    def margins(self) -> np.ndarray:
        """``(n_margins, n_steps)``, rows named by ``info.margin_names``."""
        if not self._margins:
            return np.zeros((len(self.info.margin_names), 0))
        return np.column_stack(self._margins)

    def violating_steps(self, tol: float) -> np.ndarray:
        """Per step: is any bound violated by more than ``tol``?"""
        m = self.margins
        return np.any(m < -tol, axis=0)


class Packer:
    """One model's ``x`` of a :class:`State` and ``u`` of an :class:`Action`, one step at a time.

    The encoder packs the discrete part of every mode once (a column per (engine status, gear));
    a step copies its mode's column and writes the continuous entries into their named rows,
    which costs a small fraction of :meth:`~phev_ocp.models.encoding.Encoder.x` on one point
    (the closed loop packs twice per step).

    Parameters
    ----------
    encoder : Encoder
        ``model.encoder``.
    """

    def __init__(self, encoder):
        G = encoder.n_gears
        en = np.repeat([0, 1], G)
        gear = np.tile(np.arange(1, G + 1), 2)
        X = encoder.x(np.zeros(en.size), en, gear)
        U = encoder.u(np.zeros(en.size), en, gear)
        keys = list(zip(en.tolist(), gear.tolist()))
        self._x = {key: X[:, j] for j, key in enumerate(keys)}
        self._u = {key: U[:, j] for j, key in enumerate(keys)}
        self._soc = encoder.x_rows["soc"].start
        self._tau = encoder.u_rows["tau_eR_nm"].start

    def x(self, state: State) -> np.ndarray:
        """``x`` of ``state`` (``(nx,)``)."""
        x = self._x[(int(state.engine_on_prev), int(state.gear_prev))].copy()
        x[self._soc] = state.soc
        return x

    def u(self, action: Action) -> np.ndarray:
        """``u`` of ``action`` (``(nu,)``)."""
        u = self._u[(int(action.engine_on), int(action.gear))].copy()
        u[self._tau] = action.tau_eR_nm
        return u
