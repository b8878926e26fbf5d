"""The one encoder of states, controls and modes: named records <-> the model's ``x`` and ``u``.

Every consumer packs and decodes ``x`` and ``u`` through :class:`Encoder` (``model.encoder``),
point by point or in batches (one column per point), so the positions of the signature
(:mod:`.signature`) are written down here and nowhere else.

Conventions
-----------
* Gears are 1-based numbers in records and a one-hot block ``gear_1 .. gear_n`` in ``u``
  (``gear_prev_1 .. gear_prev_n`` in EXT-BWD's ``x``).
* A *mode* is the discrete part of a control, (engine status, gear), numbered
  ``engine_on * n_gears + gear - 1`` (``0 .. 2 n_gears - 1``).  For EXT-BWD the mode of step
  ``k`` is the discrete state of step ``k + 1`` (eq. 34).
* Batches are columns: ``x(soc=[...])`` returns ``(nx, n)``; a scalar call returns ``(nx,)``.
* ``u`` ends with the wheel-brake control ``brake_w_nm`` (>= 0, N m at the wheels), 0 unless a
  caller sets it: a method that brakes explicitly (the NLP) uses it, every other consumer packs 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class State:
    """A backward model's state as a named record.

    Attributes
    ----------
    soc : float
        Battery state of charge (fraction).
    engine_on_prev : int
        Engine status of the previous step (0/1).
    gear_prev : int
        Gear (1-based) of the previous step.
    """

    soc: float
    engine_on_prev: int = 0
    gear_prev: int = 1


@dataclass(frozen=True)
class Encoder:
    """Packs and decodes ``x``, ``u`` and modes of one model (see module doc).

    Parameters
    ----------
    n_gears : int
    extended : bool
        EXT-BWD (``x = (soc, engine_on_prev, gear_prev_1..n)``) or BWD (``x = (soc,)``).
    """

    n_gears: int
    extended: bool

    # ---- positions ----------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return 1 + (1 + self.n_gears if self.extended else 0)

    @property
    def nu(self) -> int:
        return 3 + self.n_gears

    @property
    def n_modes(self) -> int:
        return 2 * self.n_gears

    #: rows of ``x`` and ``u`` by name (slices, so symbolic and numeric arrays index alike)
    @property
    def x_rows(self) -> dict[str, slice]:
        out = {"soc": slice(0, 1)}
        if self.extended:
            out["engine_on_prev"] = slice(1, 2)
            out["gear_prev"] = slice(2, 2 + self.n_gears)
        return out

    @property
    def u_rows(self) -> dict[str, slice]:
        g = self.n_gears
        return {"tau_eR_nm": slice(0, 1), "engine_on": slice(1, 2), "gear": slice(2, 2 + g),
                "brake_w_nm": slice(2 + g, 3 + g)}

    # ---- symbolic split (models and transcriptions) --------------------------------------
    def split_x(self, x) -> dict:
        """``soc`` (scalar), and for EXT-BWD ``engine_on_prev`` (scalar), ``gear_prev`` (one-hot
        block) of a symbolic or numeric ``x`` column."""
        r = self.x_rows
        out = {"soc": x[r["soc"].start]}
        if self.extended:
            out["engine_on_prev"] = x[r["engine_on_prev"].start]
            out["gear_prev"] = x[r["gear_prev"]]
        return out

    def split_u(self, u) -> dict:
        """``tau_eR_nm``, ``engine_on``, ``brake_w_nm`` (scalars) and ``gear`` (one-hot block) of a
        ``u`` column."""
        r = self.u_rows
        return {"tau_eR_nm": u[r["tau_eR_nm"].start], "engine_on": u[r["engine_on"].start],
                "gear": u[r["gear"]], "brake_w_nm": u[r["brake_w_nm"].start]}

    def x_symbolic(self, soc, engine_on_prev=None, gear_prev=None):
        """A symbolic ``x`` column from its parts (EXT-BWD: ``engine_on_prev`` scalar and
        ``gear_prev`` weights; BWD ignores them): the inverse of :meth:`split_x`."""
        if not self.extended:
            return ca.vertcat(soc)
        return ca.vertcat(soc, engine_on_prev, gear_prev)

    def u_symbolic(self, tau_eR_nm, engine_on, gear, brake_w_nm=0.0):
        """A symbolic ``u`` column from its parts (``gear``: the weights): the inverse of
        :meth:`split_u`."""
        return ca.vertcat(tau_eR_nm, engine_on, gear, brake_w_nm)

    # ---- packing ------------------------------------------------------------------------
    def x(self, soc, engine_on_prev=0.0, gear_prev=1) -> np.ndarray:
        """State columns from SoC, previous engine status and 1-based previous gear (broadcast);
        ``(nx,)`` for scalars, ``(nx, n)`` for arrays.  BWD ignores the discrete part."""
        scalar = np.ndim(soc) == 0 and np.ndim(engine_on_prev) == 0 and np.ndim(gear_prev) == 0
        soc, en, g = np.broadcast_arrays(np.asarray(soc, float), np.asarray(engine_on_prev, float),
                                         np.asarray(gear_prev))
        soc, en, g = soc.ravel(), en.ravel(), g.ravel().astype(int)
        n = soc.size
        X = np.zeros((self.nx, n))
        X[0] = soc
        if self.extended:
            self._check_gears(g)
            X[1] = en
            X[2 + g - 1, np.arange(n)] = 1.0
        return X[:, 0] if scalar else X

    def x_of(self, state: State) -> np.ndarray:
        """``x`` of a :class:`State`."""
        return self.x(state.soc, state.engine_on_prev, state.gear_prev)

    def u(self, tau_eR_nm, engine_on, gear, brake_w_nm=0.0) -> np.ndarray:
        """Control columns from engine torque reference, engine status, 1-based gear and wheel
        brake (broadcast); ``(nu,)`` for scalars, ``(nu, n)`` for arrays."""
        scalar = all(np.ndim(a) == 0 for a in (tau_eR_nm, engine_on, gear, brake_w_nm))
        tau, en, g, b = np.broadcast_arrays(np.asarray(tau_eR_nm, float), np.asarray(engine_on, float),
                                            np.asarray(gear), np.asarray(brake_w_nm, float))
        tau, en, g, b = tau.ravel(), en.ravel(), g.ravel().astype(int), b.ravel()
        self._check_gears(g)
        n = tau.size
        r = self.u_rows
        U = np.zeros((self.nu, n))
        U[r["tau_eR_nm"].start], U[r["engine_on"].start], U[r["brake_w_nm"].start] = tau, en, b
        U[r["gear"].start + g - 1, np.arange(n)] = 1.0
        return U[:, 0] if scalar else U

    def u_relaxed(self, tau_eR_nm, engine_on, gear_weights, brake_w_nm=0.0) -> np.ndarray:
        """Control columns with fractional gear weights ``(n_gears, n)`` (relaxations)."""
        gw = np.asarray(gear_weights, float).reshape(self.n_gears, -1)
        n = gw.shape[1]
        r = self.u_rows
        U = np.zeros((self.nu, n))
        for name, val in (("tau_eR_nm", tau_eR_nm), ("engine_on", engine_on), ("brake_w_nm", brake_w_nm)):
            U[r[name].start] = np.broadcast_to(np.asarray(val, float).ravel(), (n,))
        U[r["gear"]] = gw
        return U

    # ---- decoding -----------------------------------------------------------------------
    def decode_x(self, X) -> dict[str, np.ndarray]:
        """``soc``, ``engine_on_prev`` (rounded) and ``gear_prev`` (1-based, argmax) of state
        columns; BWD reports ``engine_on_prev = 0`` and ``gear_prev = 0`` (unknown)."""
        X = np.asarray(X, float)
        X2 = X.reshape(self.nx, -1)
        out = {"soc": X2[0].copy()}
        if self.extended:
            out["engine_on_prev"] = np.rint(X2[1]).astype(int)
            out["gear_prev"] = np.argmax(X2[2:], axis=0) + 1
        else:
            out["engine_on_prev"] = np.zeros(X2.shape[1], dtype=int)
            out["gear_prev"] = np.zeros(X2.shape[1], dtype=int)
        if X.ndim == 1:
            out = {k: v[0] for k, v in out.items()}
        return out

    def state_of(self, x) -> State:
        """A :class:`State` of one ``x`` column (BWD: previous mode unknown, 0 and gear 1)."""
        d = self.decode_x(np.asarray(x, float).ravel())
        return State(float(d["soc"]), int(d["engine_on_prev"]), int(d["gear_prev"]) or 1)

    def decode_u(self, U) -> dict[str, np.ndarray]:
        """``tau_eR_nm``, ``engine_on``, ``gear`` (1-based, argmax of the weights),
        ``gear_weights`` ``(n_gears, n)`` and ``brake_w_nm`` of control columns."""
        U = np.asarray(U, float)
        U2 = U.reshape(self.nu, -1)
        r = self.u_rows
        gw = U2[r["gear"]]
        out = {"tau_eR_nm": U2[r["tau_eR_nm"].start].copy(), "engine_on": U2[r["engine_on"].start].copy(),
               "gear": np.argmax(gw, axis=0) + 1, "gear_weights": gw.copy(),
               "brake_w_nm": U2[r["brake_w_nm"].start].copy()}
        if U.ndim == 1:
            out = {k: (v[:, 0] if k == "gear_weights" else v[0]) for k, v in out.items()}
        return out

    # ---- modes --------------------------------------------------------------------------
    def mode(self, engine_on, gear):
        """Mode number(s) ``engine_on * n_gears + gear - 1``."""
        return (np.rint(np.asarray(engine_on, float)).astype(np.int64) * self.n_gears
                + np.asarray(gear, np.int64) - 1)

    def mode_parts(self, mode):
        """``(engine_on, gear)`` of mode number(s)."""
        d = np.asarray(mode, np.int64)
        return d // self.n_gears, d % self.n_gears + 1

    def x_mode(self, X) -> np.ndarray:
        """The previous mode held in EXT-BWD state columns."""
        d = self.decode_x(X)
        return self.mode(d["engine_on_prev"], d["gear_prev"])

    def _check_gears(self, g: np.ndarray) -> None:
        if g.size and (g.min() < 1 or g.max() > self.n_gears):
            raise ValueError(f"gear numbers must be 1..{self.n_gears}, got {g.min()}..{g.max()}")
