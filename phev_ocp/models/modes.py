"""The one enumerator of candidate modes and engine-torque levels, asked of the model.

A *mode* is (engine status, gear) (:mod:`.encoding`).  Which modes can run at a step, and the
engine's full-load torque in each, is screened by one batched call of the model's ``step`` over
every (step, mode) at ``tau_eR = 0`` with no transient (for EXT-BWD the previous mode equals the
mode).  From the screen, :func:`candidates` lists a step's candidate controls: engine off in
every usable gear, and engine on at ``levels`` fractions of the full-load torque in every
gear where the engine can run.  DP, the NLP's mode masks and warm start, the integer recovery
and the controllers all enumerate through this module; none re-codes a limit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .signature import MARGIN_NAMES

#: the margins that decide whether a mode can run at a step at all (they do not depend on the
#: torque reference or on SoC)
SPEED_MARGINS = ("engine_speed_min_radps", "engine_speed_max_radps", "mg_speed_max_radps")
MARGIN_TOL = 1e-9  # margins are exact model outputs; this only absorbs round-off at a bound


@dataclass(frozen=True)
class ModeScreen:
    """Per (engine status, gear, step): can the mode run, and the engine's full-load torque.

    Attributes
    ----------
    speed_ok : ndarray of bool, shape (2, n_gears, N)
        Every speed margin (``SPEED_MARGINS``) holds.
    engine_max_torque_nm : ndarray, shape (n_gears, N)
        The model's ``engine_torque_max_nm`` margin with the engine on at ``tau_eR = 0``: the
        full-load torque at the gear's engine speed.
    outputs : dict of str -> ndarray, shape (2, n_gears, N)
        Every named output of ``step`` at the screening points (``margins``: (12, 2, n_gears, N)).
    """

    speed_ok: np.ndarray
    engine_max_torque_nm: np.ndarray
    outputs: dict

    @property
    def n_steps(self) -> int:
        return self.speed_ok.shape[2]

    @property
    def n_gears(self) -> int:
        return self.speed_ok.shape[1]

    def engine_on_gears(self, k: int) -> np.ndarray:
        """1-based gears where the engine can run at step ``k`` (speed bounds, torque >= 0)."""
        return np.flatnonzero(self.speed_ok[1, :, k] & (self.engine_max_torque_nm[:, k] >= 0)) + 1

    def engine_off_gears(self, k: int) -> np.ndarray:
        """1-based gears usable with the engine off at step ``k``."""
        return np.flatnonzero(self.speed_ok[0, :, k]) + 1


def screen_modes(model, v: np.ndarray, p=None, soc: float | None = None, evaluate=None) -> ModeScreen:
    """Screen every mode at every step of ``v`` (3 x N) in one batched evaluation of ``step``.

    ``soc`` (default: the bottom of the battery window) only matters for outputs the caller
    reads from ``outputs``; the screen itself uses margins that do not depend on it.
    ``evaluate(X, U, V) -> dict`` (columns in, named outputs with at least ``margins`` out)
    replaces ``model.evaluate`` for a caller that holds a compiled evaluation of ``step``.
    """
    enc = model.encoder
    G = model.n_gears
    v = np.asarray(v, float)
    N = v.shape[1]
    en = np.repeat([0, 1], G * N)
    gear = np.tile(np.repeat(np.arange(1, G + 1), N), 2)
    k = np.tile(np.arange(N), 2 * G)
    s = model.params.battery.soc_min_fraction if soc is None else float(soc)
    X = enc.x(np.full(en.size, s), en, gear)
    U = enc.u(np.zeros(en.size), en, gear)
    out = (evaluate or (lambda X_, U_, V_: model.evaluate(X_, U_, V_, p)))(X, U, v[:, k])
    shaped = {name: (val.reshape(val.shape[0], 2, G, N) if name == "margins" else val.reshape(2, G, N))
              for name, val in out.items() if name != "x_next"}
    m = shaped["margins"]
    rows = [MARGIN_NAMES.index(n) for n in SPEED_MARGINS]
    speed_ok = np.all(m[rows] >= -MARGIN_TOL, axis=0)
    tmax = m[MARGIN_NAMES.index("engine_torque_max_nm"), 1]
    return ModeScreen(speed_ok=speed_ok, engine_max_torque_nm=tmax, outputs=shaped)


@dataclass(frozen=True)
class Candidates:
    """Candidate controls of one step: engine off per usable gear, then engine on per gear and
    torque level.  ``engine_on``, ``gear`` (1-based) and ``tau_eR_nm`` have one entry each."""

    engine_on: np.ndarray
    gear: np.ndarray
    tau_eR_nm: np.ndarray

    @property
    def size(self) -> int:
        return int(self.gear.size)


def torque_fractions(levels: int, include_zero: bool = True) -> np.ndarray:
    """``levels`` fractions of the full-load torque spread evenly over [0, 1] (without 0 when
    ``include_zero`` is false, for callers that hold the zero-torque point already)."""
    fr = np.linspace(0.0, 1.0, int(levels))
    return fr if include_zero else fr[1:]


def candidates(screen: ModeScreen, k: int, levels: int, *, all_gears_if_none: bool = True) -> Candidates:
    """Step ``k``'s candidates: engine off in every usable gear, engine on at ``levels`` fractions
    of the full-load torque (:func:`torque_fractions`) in every gear the engine can run in.

    When no mode passes the screen (the cycle asks for a speed no gear serves), every gear is
    kept with the engine off, so that a consumer can still penalise or exclude it.
    """
    goff = screen.engine_off_gears(k)
    gon = screen.engine_on_gears(k)
    if goff.size + gon.size == 0 and all_gears_if_none:
        goff = np.arange(1, screen.n_gears + 1)
    fr = torque_fractions(levels)
    en = np.concatenate([np.zeros(goff.size), np.ones(gon.size * fr.size)])
    gear = np.concatenate([goff, np.repeat(gon, fr.size)]).astype(np.int64)
    tau = np.concatenate([np.zeros(goff.size),
                          (screen.engine_max_torque_nm[gon - 1, k][:, None] * fr[None, :]).ravel()])
    return Candidates(engine_on=en, gear=gear, tau_eR_nm=tau)
