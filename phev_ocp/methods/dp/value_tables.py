"""Value tables V(SoC, engine status, gear) exported from a DP, as terminal costs of a receding
horizon (:class:`~.receding.TerminalCost`, the ``mpc`` controller).

Two kinds:

* ``aligned``: the DP's cost-to-go ``V[k]`` itself, read at the step where the horizon ends.  On
  the cycle the DP was solved on, a horizon DP with this terminal reproduces the DP (principle of
  optimality): a check, not a controller (it knows the whole cycle).
* ``stationary``: one table for any cycle, ``mean_k (V[k, d, s] - V[k, d_ref, s_ref])`` over the
  steps before the terminal cost dominates: the price of charge (its slope), its curvature and what
  being in each (engine status, gear) is worth.  Built on *another* cycle it is what a vehicle on
  the road can have.

Both come from :class:`~.value.ValueFunction` (``DPSolver.solve_with_value``); the DP itself is
unchanged.  A table is saved and loaded as JSON (:meth:`ValueTable.to_json`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from ...errors import InputError

KINDS = ("stationary", "aligned")


def _fill_rows(V: np.ndarray, soc: np.ndarray) -> np.ndarray:
    """Finite everywhere: a row's +inf nodes are extrapolated linearly from its finite ends; a row
    without two finite nodes takes the lowest finite row at each node."""
    V = np.array(V, dtype=float)
    ok_rows = []
    for d in range(V.shape[0]):
        fin = np.isfinite(V[d])
        if fin.sum() >= 2:
            i = np.flatnonzero(fin)
            lo, hi = i[0], i[-1]
            sl_lo = (V[d, i[1]] - V[d, lo]) / (soc[i[1]] - soc[lo])
            sl_hi = (V[d, hi] - V[d, i[-2]]) / (soc[hi] - soc[i[-2]])
            V[d] = np.interp(soc, soc[fin], V[d, fin])
            V[d, :lo] = V[d, lo] + sl_lo * (soc[:lo] - soc[lo])
            V[d, hi + 1:] = V[d, hi] + sl_hi * (soc[hi + 1:] - soc[hi])
            ok_rows.append(d)
    if not ok_rows:
        raise ValueError("value table: no mode has two finite nodes")
    floor = np.min(V[ok_rows], axis=0)
    for d in range(V.shape[0]):
        if d not in ok_rows:
            V[d] = floor
    return V


@dataclass(frozen=True)
class ValueTable:
    """A cost-to-go table [kg] on SoC nodes per discrete state (mode; one row for BWD).

    Attributes
    ----------
    kind : {"stationary", "aligned"}
    soc_nodes : ndarray, shape (n,)
    values : ndarray, shape (n_modes, n) (stationary) or (N + 1, n_modes, n) (aligned)
    source : dict
        Where it comes from (model, cycle, DP preset, steps averaged).
    """

    kind: str
    soc_nodes: np.ndarray
    values: np.ndarray
    source: dict = field(default_factory=dict)

    @property
    def n_modes(self) -> int:
        return self.values.shape[-2]

    def at(self, k_end: int, soc: np.ndarray) -> np.ndarray:
        """``(n_modes, soc.size)``: the table at SoCs ``soc`` (linear; beyond the nodes, the end
        slopes), for a horizon that ends at step ``k_end`` (read by ``aligned`` only)."""
        V = self.values if self.kind == "stationary" else self.values[min(int(k_end), self.values.shape[0] - 1)]
        s, x = self.soc_nodes, np.asarray(soc, float)
        out = np.empty((V.shape[0], x.size))
        for d in range(V.shape[0]):
            row = V[d]
            y = np.interp(x, s, row)
            lo, hi = x < s[0], x > s[-1]
            if lo.any():
                y[lo] = row[0] + (row[1] - row[0]) / (s[1] - s[0]) * (x[lo] - s[0])
            if hi.any():
                y[hi] = row[-1] + (row[-1] - row[-2]) / (s[-1] - s[-2]) * (x[hi] - s[-1])
            out[d] = y
        return out

    def slope_kg_per_soc(self, soc: float, mode: int = 0) -> float:
        """``dV/dSoC`` of the stationary table at ``soc`` (minus: the price of charge)."""
        V = self.values if self.kind == "stationary" else self.values[0]
        return float(np.interp(soc, self.soc_nodes, np.gradient(V[mode], self.soc_nodes)))

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def from_value_function(cls, vf, kind: str = "stationary", *, soc_reference: float = 0.3,
                            steps: tuple[float, float] = (0.0, 0.8), source: dict | None = None) -> "ValueTable":
        """A table of ``vf`` (:class:`~.value.ValueFunction`).

        Parameters
        ----------
        kind : {"stationary", "aligned"}
        soc_reference : float
            ``stationary``: every step's table is taken relative to its value at this SoC (the
            lowest over modes), so that the steps can be averaged.
        steps : (float, float)
            ``stationary``: the fraction of the cycle averaged (default the first 80 %, before the
            terminal cost shapes V).
        """
        if kind not in KINDS:
            raise InputError("value table", "kind", kind, "one of " + ", ".join(KINDS))
        soc = np.asarray(vf.soc_grid, float)
        src = dict(vf.metadata, kind=kind, **(source or {}))
        if kind == "aligned":
            return cls(kind, soc, np.array(vf.V, dtype=float), src)
        N = vf.V.shape[0] - 1
        k0, k1 = int(steps[0] * N), max(int(steps[1] * N), int(steps[0] * N) + 1)
        acc = np.zeros(vf.V.shape[1:])
        cnt = np.zeros(vf.V.shape[1:])
        for k in range(k0, k1):
            Vk = vf.V[k]
            ref = [np.interp(soc_reference, soc, r) for r in Vk if np.isfinite(r).all()]
            if not ref:
                fin = [r for r in Vk if np.isfinite(r).sum() >= 2]
                ref = [np.interp(soc_reference, soc[np.isfinite(r)], r[np.isfinite(r)]) for r in fin]
            if not ref:
                continue
            rel = Vk - min(ref)
            ok = np.isfinite(rel)
            acc[ok] += rel[ok]
            cnt[ok] += 1
        mean = np.where(cnt > 0, acc / np.maximum(cnt, 1), np.inf)
        src.update(steps_averaged=[k0, k1], soc_reference=soc_reference)
        return cls(kind, soc, _fill_rows(mean, soc), src)

    def to_json(self) -> str:
        """The table as JSON (stationary tables only: an aligned one is as long as its cycle)."""
        if self.kind != "stationary":
            raise ValueError("only a stationary value table is saved")
        return json.dumps({"kind": self.kind, "soc_nodes": self.soc_nodes.tolist(),
                           "values_kg": self.values.tolist(), "source": self.source}) + "\n"

    @classmethod
    def from_json(cls, text: str, source: str = "<value table>") -> "ValueTable":
        try:
            d = json.loads(text)
            soc = np.asarray(d["soc_nodes"], float)
            V = np.asarray(d["values_kg"], float)
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(source, "value table", str(exc)[:60], "JSON with soc_nodes and values_kg") from None
        if d.get("kind") != "stationary" or V.ndim != 2 or V.shape[1] != soc.size or soc.size < 2 \
                or np.any(np.diff(soc) <= 0) or not np.isfinite(V).all():
            raise InputError(source, "values_kg", f"shape {V.shape}",
                             "a stationary table: finite (modes x SoC nodes), increasing SoC nodes")
        return cls("stationary", soc, V, dict(d.get("source", {})))
