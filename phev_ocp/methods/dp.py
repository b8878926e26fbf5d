"""Exact dynamic programming on the BWD and EXT-BWD models (paper section 5, eqs 31-40).

States are the SoC grid for BWD and (SoC grid x EN_prev x h_prev) for EXT-BWD; controls are
"engine off" (``tau_eR = 0, EN = 0``) and "engine on" with ``torque_levels`` engine torque
references spanning ``[0, tau_e,max(omega_e)]``, in every gear whose speed bounds hold.

How the problem's structure is used (docs/dp.md has the long version)
-------------------------------------------------------------------------
* SoC enters the model only through the battery Function.  So per step, every
  SoC-independent output of ``step`` (fuel, battery power, the non-battery margins) is tabulated
  once over all (previous discrete state, control) columns in one batched, compiled, threaded
  call -- not per SoC node.  A structural Jacobian check confirms the independence for the model
  at hand before anything is tabulated.
* The battery Function is tabulated once on (SoC grid x fine P_batt grid); the recursion
  interpolates it linearly in P_batt (numba).  The current/discriminant bounds of the table
  become a feasible P_batt interval per SoC node (conservative by < one P step).
* EN_prev and h_prev at k+1 are the controls at k, so each cost-to-go lookup is a 1-D linear
  interpolation in SoC on the cost-to-go row of the chosen control's discrete state.

Cost: fuel plus, for ``constraints: penalty``, ``K_g`` per violated bound of eq. 39 (the model's
margins), or (default ``constraints: exclude``) violated bounds excluded (``K_g -> inf``); terminal
``K_f (SoC_N - SoC_f)^2`` (eq. 40, ``terminal: penalty``) or a hard band ``|SoC_N - SoC_f| <=
terminal_band`` with the same quadratic inside it (``terminal: exact``).  The reported fuel is the
re-simulation of the DP's control sequence through ``model.step``.
"""
from __future__ import annotations

import ctypes
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import casadi as ca
import numpy as np

from .. import codegen
from ..errors import InputError
from ..progress import progress
from ..registry import SOLVERS

#: Margins computed from the battery Function (SoC-dependent); every other margin must be
#: SoC-independent, which :func:`_check_structure` verifies on the model's expression graph.
BATTERY_MARGINS = ("soc_min", "soc_max", "battery_discharge_current_a", "battery_charge_current_a",
                   "battery_power_discriminant_v2")
SPEED_MARGINS = ("engine_speed_min_radps", "engine_speed_max_radps", "mg_speed_max_radps")
MARGIN_TOL = 1e-9  # margins are exact model outputs; this only absorbs round-off at a bound

DEFAULTS: dict[str, Any] = {
    "soc_min": 0.20,
    "soc_max": 0.40,
    "soc_levels": 200,
    "torque_levels": 200,
    "constraints": "exclude",
    "k_g": 1e12,
    "terminal": "penalty",
    "k_f": 1e6,
    "terminal_band": None,
    "terminal_tol": 0.005,
    "p_levels": 2001,
    "codegen": True,
    "threads": 0,
}
OPTION_HELP = {
    "soc_min": "lowest SoC grid node, a fraction in (0, 1)",
    "soc_max": "highest SoC grid node, a fraction in (0, 1), > soc_min",
    "soc_levels": "number of SoC grid nodes, a whole number >= 2",
    "torque_levels": "engine-torque levels per gear, a whole number >= 2",
    "constraints": "exclude (infeasible controls skipped) or penalty (K_g per violated bound, eq. 39)",
    "k_g": "penalty per violated bound, a positive number",
    "terminal": "penalty (K_f (SoC_N - SoC_f)^2, eq. 40) or exact (hard band around SoC_f)",
    "k_f": "terminal SoC weight, a number >= 0",
    "terminal_band": "half-width of the exact terminal band (default: one SoC grid step), a positive number",
    "terminal_tol": "largest |SoC(t_f) - SoC_f| reported as ok, a positive number",
    "p_levels": "battery-power nodes of the battery table, a whole number >= 101",
    "codegen": "true: compile the tabulation Function to C (cached); false: CasADi VM",
    "threads": "threads for the compiled tabulation, 0 = all cores",
}
CONSTRAINT_MODES = ("exclude", "penalty")
TERMINAL_MODES = ("penalty", "exact")


# ------------------------------------------------------------------------------------------
# Options
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DPOptions:
    """Validated DP options (see ``OPTION_HELP``)."""

    soc_min: float = DEFAULTS["soc_min"]
    soc_max: float = DEFAULTS["soc_max"]
    soc_levels: int = DEFAULTS["soc_levels"]
    torque_levels: int = DEFAULTS["torque_levels"]
    constraints: str = DEFAULTS["constraints"]
    k_g: float = DEFAULTS["k_g"]
    terminal: str = DEFAULTS["terminal"]
    k_f: float = DEFAULTS["k_f"]
    terminal_band: float | None = DEFAULTS["terminal_band"]
    terminal_tol: float = DEFAULTS["terminal_tol"]
    p_levels: int = DEFAULTS["p_levels"]
    codegen: bool = DEFAULTS["codegen"]
    threads: int = DEFAULTS["threads"]

    @property
    def soc_grid(self) -> np.ndarray:
        return np.linspace(self.soc_min, self.soc_max, self.soc_levels)

    @property
    def soc_step(self) -> float:
        return (self.soc_max - self.soc_min) / (self.soc_levels - 1)


def _num(src, key, val, allowed, *, integer=False, lo=None, hi=None, lo_open=False, hi_open=False):
    if isinstance(val, str):  # YAML 1.1 reads "1e4" as a string
        try:
            val = float(val)
        except ValueError:
            raise InputError(src, key, val, allowed) from None
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise InputError(src, key, val, allowed)
    if integer and (not isinstance(val, int) and not float(val).is_integer()):
        raise InputError(src, key, val, allowed)
    v = int(val) if integer else float(val)
    if not np.isfinite(v):
        raise InputError(src, key, val, allowed)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise InputError(src, key, val, allowed)
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise InputError(src, key, val, allowed)
    return v


def parse_options(options: Mapping[str, Any], source: str = "<dp options>") -> DPOptions:
    """Validate a preset's options; unknown keys and bad values raise :class:`InputError`."""
    src = str(source)
    for k in options:
        if k not in DEFAULTS:
            raise InputError(src, k, options[k], "unknown dp option; allowed: " + ", ".join(DEFAULTS))
    o = {**DEFAULTS, **dict(options)}
    h = OPTION_HELP
    out = dict(
        soc_min=_num(src, "soc_min", o["soc_min"], h["soc_min"], lo=0, hi=1, lo_open=True, hi_open=True),
        soc_max=_num(src, "soc_max", o["soc_max"], h["soc_max"], lo=0, hi=1, lo_open=True, hi_open=True),
        soc_levels=_num(src, "soc_levels", o["soc_levels"], h["soc_levels"], integer=True, lo=2),
        torque_levels=_num(src, "torque_levels", o["torque_levels"], h["torque_levels"], integer=True, lo=2),
        k_g=_num(src, "k_g", o["k_g"], h["k_g"], lo=0, lo_open=True),
        k_f=_num(src, "k_f", o["k_f"], h["k_f"], lo=0),
        terminal_tol=_num(src, "terminal_tol", o["terminal_tol"], h["terminal_tol"], lo=0, lo_open=True),
        p_levels=_num(src, "p_levels", o["p_levels"], h["p_levels"], integer=True, lo=101),
        threads=_num(src, "threads", o["threads"], h["threads"], integer=True, lo=0),
    )
    if out["soc_max"] <= out["soc_min"]:
        raise InputError(src, "soc_max", o["soc_max"], f"> soc_min = {out['soc_min']} (inverted SoC bounds)")
    for key, modes in (("constraints", CONSTRAINT_MODES), ("terminal", TERMINAL_MODES)):
        if o[key] not in modes:
            raise InputError(src, key, o[key], "one of " + ", ".join(modes))
        out[key] = o[key]
    tb = o["terminal_band"]
    out["terminal_band"] = None if tb is None else _num(src, "terminal_band", tb, h["terminal_band"],
                                                         lo=0, lo_open=True)
    if not isinstance(o["codegen"], bool):
        raise InputError(src, "codegen", o["codegen"], h["codegen"])
    out["codegen"] = o["codegen"]
    return DPOptions(**out)


# ------------------------------------------------------------------------------------------
# Model structure and batched evaluation of the SoC-independent outputs
# ------------------------------------------------------------------------------------------
TAB_OUTPUTS = ("fuel_kg", "p_batt_w", "n_violated", "n_speed_violated", "engine_torque_max_nm")


def _tab_function(model) -> ca.Function:
    """SX Function of the SoC-independent outputs the DP needs (pruned of the battery).

    Outputs: fuel [kg], battery power [W], number of violated non-battery margins, number of
    violated speed margins, and the engine-torque-max margin (= tau_e,max(omega_e) at tau_eR=0).
    """
    from ..models.signature import MARGIN_NAMES

    x, u, v, p, r = model.symbolic_step()
    mg = r["margins"]
    idx = [i for i, n in enumerate(MARGIN_NAMES) if n not in BATTERY_MARGINS]
    sidx = [MARGIN_NAMES.index(n) for n in SPEED_MARGINS]
    nviol = sum(ca.if_else(mg[i] < -MARGIN_TOL, 1, 0) for i in idx)
    nspeed = sum(ca.if_else(mg[i] < -MARGIN_TOL, 1, 0) for i in sidx)
    tmax = mg[MARGIN_NAMES.index("engine_torque_max_nm")]
    return ca.Function("dp_tab", [x, u, v, p], [r["fuel_kg"], r["p_batt_w"], nviol, nspeed, tmax],
                       ["x", "u", "v", "p"], list(TAB_OUTPUTS))


def _check_structure(model) -> None:
    """Verify (structurally, on the expression graph) that the tabulated outputs do not depend
    on SoC; the whole tabulation scheme rests on it."""
    from ..models.signature import MARGIN_NAMES

    key = ("dp_structure_ok",)
    if model._cache.get(key):
        return
    x, u, v, p, r = model.symbolic_step()
    mg = r["margins"]
    exprs = {"fuel_kg": r["fuel_kg"], "p_batt_w": r["p_batt_w"]}
    exprs.update({n: mg[i] for i, n in enumerate(MARGIN_NAMES) if n not in BATTERY_MARGINS})
    dep = [n for n, e in exprs.items() if ca.jacobian(e, x[0]).nnz() > 0]
    if dep:
        raise RuntimeError("dp: the model's " + ", ".join(dep) + " depend on SoC; the DP tabulation "
                           "assumes SoC enters only through the battery Function")
    model._cache[key] = True


_WRAPPER_C = r"""
#include <stdlib.h>
#ifdef _OPENMP
#include <omp.h>
#endif
CASADI_SYMBOL_EXPORT int dp_eval_cols(long long n, int nthreads, const double* X, long long nx,
    const double* U, long long nu, const double* V, long long nv, const double* P,
    double* o0, double* o1, double* o2, double* o3, double* o4) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  int fail = 0;
  dp_tab_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  if (nthreads < 1) nthreads = 1;
#pragma omp parallel num_threads(nthreads)
  {
    const casadi_real** arg = (const casadi_real**) malloc(sizeof(casadi_real*) * (sz_arg + 4));
    casadi_real** res = (casadi_real**) malloc(sizeof(casadi_real*) * (sz_res + 5));
    casadi_int* iw = (casadi_int*) malloc(sizeof(casadi_int) * (sz_iw + 1));
    casadi_real* w = (casadi_real*) malloc(sizeof(casadi_real) * (sz_w + 1));
    long long i;
#pragma omp for schedule(static)
    for (i = 0; i < n; ++i) {
      arg[0] = X + i * nx; arg[1] = U + i * nu; arg[2] = V + i * nv; arg[3] = P;
      res[0] = o0 + i; res[1] = o1 + i; res[2] = o2 + i; res[3] = o3 + i; res[4] = o4 + i;
      if (dp_tab(arg, res, iw, w, 0)) fail = 1;
    }
    free(arg); free(res); free(iw); free(w);
  }
  return fail;
}
"""


def _compile(fun: ca.Function) -> Path | None:
    """Generate C for ``fun`` plus the threaded column loop, compile it (cached by a hash of the
    source, see :mod:`phev_ocp.codegen`).  Returns the library path, or None when no compiler works."""
    src = codegen.generate_source([fun], "dp_tab") + _WRAPPER_C
    flags = ["-O3", "-fopenmp"]
    return codegen.compile_source(src, "dp_tab", "dp", [flags, flags[:-1]])  # without OpenMP if unsupported


class ColumnEvaluator:
    """Evaluates ``TAB_OUTPUTS`` of a model on columns (x, u, v) in one batched call.

    Uses generated C with an OpenMP loop when a compiler is available (``codegen``), otherwise
    the CasADi VM through a fixed-size map and the zero-copy buffer interface.
    """

    CHUNK = 8192

    def __init__(self, model, codegen: bool = True, threads: int = 0):
        self.model = model
        self.fun = _tab_function(model)
        self.threads = threads or os.cpu_count() or 1
        self.p = np.ascontiguousarray(model.default_p(), dtype=float)
        self._lib = None
        self.backend = "casadi-vm"
        if codegen:
            key = ("dp_tab_lib",)
            lib_path = model._cache.get(key)
            if lib_path is None:
                try:
                    lib_path = _compile(self.fun)
                except (OSError, RuntimeError) as exc:  # an unusable compiler: fall back to the VM
                    warnings.warn(f"dp: C code generation failed ({exc}); using the CasADi VM")
                    lib_path = None
                model._cache[key] = lib_path or ""
            if lib_path:
                lib = ctypes.CDLL(str(lib_path))
                fn = lib.dp_eval_cols
                dp = ctypes.POINTER(ctypes.c_double)
                fn.argtypes = [ctypes.c_longlong, ctypes.c_int, dp, ctypes.c_longlong, dp, ctypes.c_longlong,
                               dp, ctypes.c_longlong, dp] + [dp] * 5
                fn.restype = ctypes.c_int
                self._lib = (lib, fn)
                self.backend = "c-openmp"
        if self._lib is None:
            self._map = self.fun.map(self.CHUNK)
            self._buf, self._eval = self._map.buffer()

    def __call__(self, X: np.ndarray, U: np.ndarray, V: np.ndarray) -> list[np.ndarray]:
        """X (n, nx), U (n, nu), V (n, 3) row-major; returns the outputs as 5 arrays of length n."""
        n = X.shape[0]
        X, U, V = (np.ascontiguousarray(a, dtype=float) for a in (X, U, V))
        outs = [np.empty(n) for _ in TAB_OUTPUTS]
        if n == 0:
            return outs
        if self._lib is not None:
            dp = ctypes.POINTER(ctypes.c_double)
            ptr = lambda a: a.ctypes.data_as(dp)  # noqa: E731
            fail = self._lib[1](n, self.threads, ptr(X), X.shape[1], ptr(U), U.shape[1], ptr(V), 3,
                                ptr(self.p), *(ptr(o) for o in outs))
            if fail:
                raise RuntimeError("dp: compiled tabulation failed")
            return outs
        c = self.CHUNK
        ins = [np.zeros((c, a.shape[1])) for a in (X, U, V)] + [np.tile(self.p, (c, 1))]
        res = [np.zeros(c) for _ in TAB_OUTPUTS]
        for i, a in enumerate(ins):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(res):
            self._buf.set_res(i, memoryview(a))
        for s in range(0, n, c):
            m = min(c, n - s)
            for a, src in zip(ins[:3], (X, U, V)):
                a[:m] = src[s:s + m]
                a[m:] = src[s]  # pad with a valid column
            self._eval()
            for o, r in zip(outs, res):
                o[s:s + m] = r[:m]
        return outs


# ------------------------------------------------------------------------------------------
# Battery table (time-invariant): soc_next on SoC grid x P_batt grid, feasible P interval
# ------------------------------------------------------------------------------------------
@dataclass
class BatteryTable:
    """``soc_next[j, i]`` at P node j and SoC node i, and the feasible P interval per SoC node."""

    p0: float
    dp: float
    soc_next: np.ndarray  # (n_p, n_soc)
    p_lo: np.ndarray  # (n_soc,)
    p_hi: np.ndarray


def _eval_battery(model, soc: np.ndarray, p: np.ndarray) -> dict[str, np.ndarray]:
    f = model.battery
    n = soc.size
    F = f.map(n)
    buf, ev = F.buffer()
    ins = [np.ascontiguousarray(soc, dtype=float), np.ascontiguousarray(p, dtype=float)]
    outs = [np.empty(n) for _ in range(f.n_out())]
    for i, a in enumerate(ins):
        buf.set_arg(i, memoryview(a))
    for i, a in enumerate(outs):
        buf.set_res(i, memoryview(a))
    ev()
    return dict(zip(f.name_out(), outs))


def _battery_feasible(model, res: dict[str, np.ndarray]) -> np.ndarray:
    """The current and discriminant bounds of eq. 39 (margins of BATTERY_MARGINS 3-5)."""
    b = model.params.battery
    return ((res["current_a"] <= b.max_discharge_current_a + MARGIN_TOL)
            & (res["current_a"] >= -b.max_charge_current_a - MARGIN_TOL)
            & (res["discriminant_v2"] >= -MARGIN_TOL))


def build_battery_table(model, soc_grid: np.ndarray, p_levels: int) -> BatteryTable:
    """Tabulate the battery Function; the P range is the envelope of current-feasible powers."""
    ns = soc_grid.size
    wide = np.linspace(-2e6, 2e6, 2001)
    # the envelope only needs a few SoC nodes: the bounds move slowly with SoC
    sub = np.unique(np.concatenate([soc_grid[:: max(1, ns // 16)], soc_grid[-1:]]))
    S, Pw = np.meshgrid(sub, wide)
    feas = _battery_feasible(model, _eval_battery(model, S.ravel(), Pw.ravel())).reshape(S.shape)
    rows = np.flatnonzero(feas.any(axis=1))
    if rows.size == 0:
        raise RuntimeError("dp: no battery power is feasible at any SoC grid node")
    dpw = wide[1] - wide[0]
    # a margin beyond the feasible envelope keeps SoC_next right for the penalised controls of
    # relaxed steps (their power is infeasible, their SoC effect still counts)
    span = wide[rows[-1]] - wide[rows[0]]
    p_lo, p_hi = wide[rows[0]] - 0.25 * span - dpw, wide[rows[-1]] + 0.25 * span + dpw
    grid = np.linspace(p_lo, p_hi, p_levels)
    S, Pg = np.meshgrid(soc_grid, grid)
    res = _eval_battery(model, S.ravel(), Pg.ravel())
    soc_next = res["soc_next"].reshape(S.shape)
    feas = _battery_feasible(model, res).reshape(S.shape)
    lo = np.full(ns, np.inf)
    hi = np.full(ns, -np.inf)
    for i in range(ns):
        f = np.flatnonzero(feas[:, i])
        if f.size:
            # the current is monotone in P, so the feasible set is one interval; its end nodes
            # are exact model evaluations, which makes the interval conservative
            lo[i], hi[i] = grid[f[0]], grid[f[-1]]
    return BatteryTable(p0=float(grid[0]), dp=float(grid[1] - grid[0]),
                        soc_next=np.ascontiguousarray(soc_next), p_lo=lo, p_hi=hi)


# ------------------------------------------------------------------------------------------
# numba kernels: backward recursion and forward pass on tabulated model outputs
# ------------------------------------------------------------------------------------------
_KERNELS: dict = {}


def prange(*args):  # replaced by numba.prange when the kernels are compiled
    return range(*args)


BOUND_TOL = 1e-9  # SoC round-off allowed at a feasible-interval end
TIE_KG = 1e-9  # costs closer than this (1 microgram) are a tie


def _cell(t, n):
    """Grid coordinate ``t`` clamped to [0, n-1] and the index of its cell's left node."""
    if t < 0.0:
        t = 0.0
    if t > n - 1:
        t = n - 1.0
    m = int(t)
    if m > n - 2:
        m = n - 2
    return m, t


def _lookup_v(vrow, bnd, sn, s0, inv_hs, ns):
    """Cost-to-go at ``sn`` (boundary-line interpolation).

    ``bnd = (lo, hi, V(lo), V(hi))``: the feasible SoC interval, kept as continuous numbers
    (so it neither shrinks nor grows with the grid), and the cost-to-go at its ends.  Outside it
    the result is +inf; inside, linear interpolation between the nearest points left and right
    of ``sn`` among the grid nodes inside the interval (nodes outside hold +inf) and its ends.
    """
    lo = bnd[0]
    hi = bnd[1]
    if sn < lo - BOUND_TOL or sn > hi + BOUND_TOL:
        return np.inf
    m, t = _cell((sn - s0) * inv_hs, ns)
    vl = vrow[m]
    vr = vrow[m + 1]
    if vl < np.inf and vr < np.inf:  # both nodes inside the interval: the common case
        return vl + (t - m) * (vr - vl)
    if sn < lo:
        sn = lo
    if sn > hi:
        sn = hi
    h = 1.0 / inv_hs
    xl = s0 + m * h
    xr = xl + h
    if vl == np.inf:
        xl = lo
        vl = bnd[2]
    if vr == np.inf:
        xr = hi
        vr = bnd[3]
    if vl == np.inf or vr == np.inf:
        return np.inf
    if xr - xl <= 1e-15:
        return vl
    return vl + (sn - xl) / (xr - xl) * (vr - vl)


def _p_index(p, p0, inv_dp, npn):
    t = (p - p0) * inv_dp
    out = 0.0
    if t < 0.0:
        t = 0.0
        out = 1.0
    if t > npn - 1:
        t = npn - 1.0
        out = 1.0
    j = int(t)
    if j > npn - 2:
        j = npn - 2
    return j, t - j, out


def _soc_step_at(bt, j, w, soc, s0, inv_hs, ns):
    """soc_next at an off-grid SoC: the increment soc_next - soc varies slowly with SoC."""
    i0, ts = _cell((soc - s0) * inv_hs, ns)
    ws = ts - i0
    da = bt[j, i0] + w * (bt[j + 1, i0] - bt[j, i0]) - (s0 + i0 / inv_hs)
    db = bt[j, i0 + 1] + w * (bt[j + 1, i0 + 1] - bt[j, i0 + 1]) - (s0 + (i0 + 1) / inv_hs)
    return soc + (1.0 - ws) * da + ws * db, i0


def _p_ok_at(p, soc, p_lo, p_hi, s0, inv_hs, ns):
    """Battery power feasible at an off-grid SoC: inside both bracketing nodes' intervals."""
    ts = (soc - s0) * inv_hs
    i0 = int(ts)
    if i0 < 0:
        i0 = 0
    if i0 > ns - 2:
        i0 = ns - 2
    if ts - i0 <= 1e-9:
        return p_lo[i0] <= p <= p_hi[i0]
    if ts - i0 >= 1.0 - 1e-9:
        return p_lo[i0 + 1] <= p <= p_hi[i0 + 1]
    return max(p_lo[i0], p_lo[i0 + 1]) <= p <= min(p_hi[i0], p_hi[i0 + 1])


def _step_cost_at(soc, a, nc, fuel, pb, pen, nextd, vnext, bnext, bt, bt_p0, bt_inv_dp, p_lo, p_hi,
                  s0, inv_hs, kg, exclude, gear, prefer):
    """Best control at one off-grid SoC: (cost, control index, soc_next, penalty count).

    Ties within TIE_KG go to a control in gear ``prefer`` (the previous gear), so gears that
    cost the same (at standstill, or in BWD) do not show up as shifts.
    """
    ns = vnext.shape[1]
    npn = bt.shape[0]
    s1 = s0 + (ns - 1) / inv_hs
    best = np.inf
    bc = -1
    bsn = soc
    bpen = 0
    for c in range(nc):
        f = fuel[a * nc + c]
        if f == np.inf:
            continue
        npc = 0 if exclude else int(pen[a * nc + c])
        p = pb[a * nc + c]
        if not _p_ok_at(p, soc, p_lo, p_hi, s0, inv_hs, ns):
            if exclude:
                continue
            npc += 1
        j, w, pout = _p_index(p, bt_p0, bt_inv_dp, npn)
        if pout > 0:
            if exclude:
                continue
            npc += 1
        sn, _ = _soc_step_at(bt, j, w, soc, s0, inv_hs, ns)
        if not exclude:
            if sn < s0:
                sn = s0
                npc += 1
            elif sn > s1:
                sn = s1
                npc += 1
        dn = nextd[c]
        cost = f + kg * npc + _lookup_v(vnext[dn], bnext[dn], sn, s0, inv_hs, ns)
        if cost < best - TIE_KG or (cost <= best + TIE_KG and cost < np.inf and gear[c] == prefer
                                    and (bc < 0 or gear[bc] != prefer)):
            best = cost
            bc = c
            bsn = sn
            bpen = npc
    return best, bc, bsn, bpen


def _backward_step(vnext, bnext, vout, bout, prev, fuel, pb, pen, nextd,
                   bt, bt_p0, bt_inv_dp, p_lo, p_hi, s0, inv_hs, kg, exclude, nblk):
    """One Bellman step for every previous discrete state.

    Parallel over (previous state, block of SoC nodes).  Exclude mode: a node's cost-to-go is
    the best over controls landing inside the next step's feasible interval; the step's own
    interval is the hull of the per-control preimages of the next interval (within the nodes
    where the control's battery power is feasible), and its end values come from a Bellman
    evaluation at those two off-grid SoCs.
    """
    na = prev.size
    nc = nextd.size
    ns = vout.shape[1]
    npn = bt.shape[0]
    s1 = s0 + (ns - 1) / inv_hs
    blk = (ns + nblk - 1) // nblk
    tmax = ns - 1.0 - 1e-9
    for task in prange(na * nblk):
        a = task // nblk
        i0 = (task % nblk) * blk
        i1 = min(i0 + blk, ns)
        d = prev[a]
        best = vout[d]
        for i in range(i0, i1):
            best[i] = np.inf
        for c in range(nc):
            f = fuel[a * nc + c]
            if f == np.inf:
                continue
            base = f + kg * pen[a * nc + c]
            p = pb[a * nc + c]
            j, w, pout = _p_index(p, bt_p0, bt_inv_dp, npn)
            base += kg * pout
            dn = nextd[c]
            vrow = vnext[dn]
            bnd = bnext[dn]
            if exclude and bnd[0] > bnd[1]:
                continue
            r0 = bt[j]
            r1 = bt[j + 1]
            if exclude:
                lo_t = bnd[0] - BOUND_TOL
                hi_t = bnd[1] + BOUND_TOL
                # branch-free sweep over the nodes (vectorisable): nodes outside [lo, hi] hold
                # +inf, so landings in the cells at the interval's ends give inf/nan here and
                # are redone below with the boundary values
                for i in range(i0, i1):
                    sn = r0[i] + w * (r1[i] - r0[i])
                    t = min(max((sn - s0) * inv_hs, 0.0), tmax)
                    m = int(t)
                    vl = vrow[m]
                    cost = base + vl + (t - m) * (vrow[m + 1] - vl)
                    if cost < best[i] and sn >= lo_t and sn <= hi_t and p >= p_lo[i] and p <= p_hi[i]:
                        best[i] = cost
                # the end cells: the SoC increment is nearly constant over the nodes, so the
                # nodes landing within one grid step of lo or hi are found from it
                dlt = r0[i0] + w * (r1[i0] - r0[i0]) - (s0 + i0 / inv_hs)
                for edge in (bnd[0], bnd[1]):
                    ic = int((edge - dlt - s0) * inv_hs)
                    for i in range(max(ic - 2, i0), min(ic + 3, i1)):
                        if p < p_lo[i] or p > p_hi[i]:
                            continue
                        sn = r0[i] + w * (r1[i] - r0[i])
                        cost = base + _lookup_v(vrow, bnd, sn, s0, inv_hs, ns)
                        if cost < best[i]:
                            best[i] = cost
                continue
            for i in range(i0, i1):
                extra = 0.0
                if p < p_lo[i] or p > p_hi[i]:
                    if exclude:
                        continue
                    extra += kg
                sn = r0[i] + w * (r1[i] - r0[i])
                if not exclude:
                    if sn < s0:
                        sn = s0
                        extra += kg
                    elif sn > s1:
                        sn = s1
                        extra += kg
                cost = base + extra + _lookup_v(vrow, bnd, sn, s0, inv_hs, ns)
                if cost < best[i]:
                    best[i] = cost
    for a in prange(na):
        d = prev[a]
        if not exclude:
            bout[d, 0] = s0
            bout[d, 1] = s1
            bout[d, 2] = vout[d, 0]
            bout[d, 3] = vout[d, ns - 1]
            continue
        blo = np.inf
        bhi = -np.inf
        for c in range(nc):
            if fuel[a * nc + c] == np.inf:
                continue
            dn = nextd[c]
            lo = bnext[dn, 0]
            hi = bnext[dn, 1]
            if lo > hi:
                continue
            p = pb[a * nc + c]
            ifirst = 0
            while ifirst < ns and (p < p_lo[ifirst] or p > p_hi[ifirst]):
                ifirst += 1
            if ifirst == ns:
                continue
            ilast = ns - 1
            while p < p_lo[ilast] or p > p_hi[ilast]:
                ilast -= 1
            j, w, pout = _p_index(p, bt_p0, bt_inv_dp, npn)
            # preimage of [lo, hi] under this control (fixed-point iterations, since the SoC
            # increment depends weakly on SoC), within its P-feasible nodes
            ca_ = lo
            cb_ = hi
            for _it in range(3):
                sa, _ = _soc_step_at(bt, j, w, ca_, s0, inv_hs, ns)
                sb, _ = _soc_step_at(bt, j, w, cb_, s0, inv_hs, ns)
                ca_ = lo - (sa - ca_)
                cb_ = hi - (sb - cb_)
            ca_ = max(ca_, s0 + ifirst / inv_hs)
            cb_ = min(cb_, s0 + ilast / inv_hs)
            if ca_ <= cb_:
                if ca_ < blo:
                    blo = ca_
                if cb_ > bhi:
                    bhi = cb_
        vlo = np.inf
        vhi = np.inf
        if blo <= bhi:
            vlo = _step_cost_at(blo, a, nc, fuel, pb, pen, nextd, vnext, bnext, bt, bt_p0, bt_inv_dp,
                                p_lo, p_hi, s0, inv_hs, kg, exclude, nextd, -1)[0]
            vhi = _step_cost_at(bhi, a, nc, fuel, pb, pen, nextd, vnext, bnext, bt, bt_p0, bt_inv_dp,
                                p_lo, p_hi, s0, inv_hs, kg, exclude, nextd, -1)[0]
        for i in range(ns):  # nodes outside the interval are never interpolated
            x = s0 + i / inv_hs
            if x < blo - BOUND_TOL or x > bhi + BOUND_TOL:
                vout[d, i] = np.inf
        bout[d, 0] = blo
        bout[d, 1] = bhi
        bout[d, 2] = vlo
        bout[d, 3] = vhi


def _forward(prev_flat, prev_off, nextd_flat, c_off, fuel, pb, pen, t_off, vall, ball, bt, bt_p0,
             bt_inv_dp, p_lo, p_hi, s0, inv_hs, kgk, exk, soc0, d0, gear_flat, gear0):
    """Re-optimises each step at the actual (off-grid) SoC with the stored cost-to-go."""
    nsteps = prev_off.size - 1
    ctrl = np.full(nsteps, -1, dtype=np.int64)
    socs = np.zeros(nsteps + 1)
    fuel_path = 0.0
    npen = 0
    soc = soc0
    d = d0
    gprev = gear0
    socs[0] = soc
    for k in range(nsteps):
        pa0, pa1 = prev_off[k], prev_off[k + 1]
        a = -1
        for q in range(pa0, pa1):
            if prev_flat[q] == d:
                a = q - pa0
        if a < 0:
            return ctrl, socs, fuel_path, npen, k
        c0, c1 = c_off[k], c_off[k + 1]
        nc = c1 - c0
        tb = t_off[k]
        na = pa1 - pa0
        cost, bc, sn, bpen = _step_cost_at(soc, a, nc, fuel[tb:tb + na * nc], pb[tb:tb + na * nc],
                                           pen[tb:tb + na * nc], nextd_flat[c0:c1], vall[k + 1], ball[k + 1],
                                           bt, bt_p0, bt_inv_dp, p_lo, p_hi, s0, inv_hs, kgk[k], exk[k] != 0,
                                           gear_flat[c0:c1], gprev)
        if bc < 0 or cost == np.inf:
            return ctrl, socs, fuel_path, npen, k
        ctrl[k] = bc
        fuel_path += fuel[tb + a * nc + bc]
        npen += bpen
        soc = sn
        socs[k + 1] = soc
        d = nextd_flat[c0 + bc]
        gprev = gear_flat[c0 + bc]
    return ctrl, socs, fuel_path, npen, nsteps


def _kernels():
    """Compile the kernels on first use (numba import and JIT are not paid by other commands)."""
    if _KERNELS:
        return _KERNELS
    import numba as nb

    g = globals()
    g["prange"] = nb.prange
    for name in ("_cell", "_lookup_v", "_p_index", "_soc_step_at", "_p_ok_at"):
        g[name] = nb.njit(inline="always", cache=True)(g[name])
    g["_step_cost_at"] = nb.njit(cache=True)(g["_step_cost_at"])
    g["_backward_step_serial"] = nb.njit(cache=True)(g["_backward_step"])
    g["_backward_step"] = nb.njit(parallel=True, cache=True)(g["_backward_step"])
    g["_forward"] = nb.njit(cache=True)(g["_forward"])
    _KERNELS.update(backward_step_serial=g["_backward_step_serial"], backward_step=g["_backward_step"], forward=g["_forward"], lookup_v=g["_lookup_v"])
    return _KERNELS


# ------------------------------------------------------------------------------------------
# Value function
# ------------------------------------------------------------------------------------------
@dataclass
class ValueFunction:
    """The DP cost-to-go ``V[k, d, i]`` [kg] on the SoC grid.

    ``d`` indexes the discrete state: ``engine_on_prev * n_gears + gear_prev - 1`` for EXT-BWD,
    always 0 for BWD.  ``V[N]`` is the terminal cost.  ``bounds[k, d, :2]`` bound the
    feasible SoC at step ``k`` (continuous, not grid nodes); outside them the cost-to-go is +inf.
    ``bounds[k, d] = (lo, hi, V(lo), V(hi))``.
    States the DP never reached hold +inf.
    """

    soc_grid: np.ndarray
    V: np.ndarray
    bounds: np.ndarray
    extended: bool
    n_gears: int
    metadata: dict = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return self.V.shape[0] - 1

    def _d(self, engine_on_prev, gear_prev) -> int:
        if not self.extended:
            return 0
        return int(round(float(engine_on_prev))) * self.n_gears + int(gear_prev) - 1

    def value(self, k: int, soc: float, engine_on_prev: float = 0, gear_prev: int = 1) -> float:
        """Cost-to-go at step ``k`` and (off-grid) ``soc``, interpolated as in the recursion."""
        d = self._d(engine_on_prev, gear_prev)
        g = self.soc_grid
        f = _kernels()["lookup_v"]
        return float(f(self.V[k, d], self.bounds[k, d], float(soc), g[0],
                       (g.size - 1) / (g[-1] - g[0]), g.size))

    def dV_dsoc(self, k: int, soc: float, engine_on_prev: float = 0, gear_prev: int = 1) -> float:
        """Slope of the cost-to-go in SoC [kg per unit SoC] at step ``k``.

        Central differences on the grid nodes (one-sided at the edges and next to infeasible
        nodes), interpolated linearly to ``soc``; NaN where no two finite neighbours exist.
        For BWD the previous engine status and gear are ignored.  The slope is negative where
        more charge saves fuel; an ECMS equivalence factor is ``-dV/dSoC`` in its own units.
        """
        row = self.V[k, self._d(engine_on_prev, gear_prev)]
        g = self.soc_grid
        n = g.size
        grad = np.full(n, np.nan)
        fin = np.isfinite(row)
        for i in range(n):
            lo, hi = max(i - 1, 0), min(i + 1, n - 1)
            if not (fin[lo] and fin[hi]):
                lo, hi = (i, hi) if fin[i] and fin[hi] else (lo, i)
            if lo != hi and fin[lo] and fin[hi]:
                grad[i] = (row[hi] - row[lo]) / (g[hi] - g[lo])
        s = min(max(soc, g[0]), g[-1])
        return float(np.interp(s, g, grad))


# ------------------------------------------------------------------------------------------
# The solver
# ------------------------------------------------------------------------------------------
@SOLVERS.register("dp")
class DPSolver:
    """Dynamic programming for BWD / EXT-BWD (``method: dp``).

    Parameters
    ----------
    options : DPOptions
        Grid, constraint and terminal settings (see :data:`OPTION_HELP`).
    source : str
        Where the options came from (for messages).
    """

    def __init__(self, options: DPOptions | None = None, source: str = "<dp>"):
        self.options = options or DPOptions()
        self.source = source

    @classmethod
    def from_options(cls, options: Mapping[str, Any], source: str = "<dp options>") -> "DPSolver":
        """Build from a preset's options; unknown or bad options raise :class:`InputError`."""
        return cls(parse_options(options, source), str(source))

    def solve(self, problem) -> "Result":  # noqa: F821
        """Solve and return the re-simulated :class:`~phev_ocp.results.Result`."""
        return self.solve_with_value(problem)[0]

    # ---- main entry --------------------------------------------------------------------
    def solve_with_value(self, problem):
        """Solve; returns ``(Result, ValueFunction)`` (the value function is None on failure
        before the backward pass)."""
        from ..results import Result, controls_matrix, result_from_controls

        o = self.options
        t_start = time.perf_counter()
        model, inputs = problem.model, problem.inputs
        b = model.params.battery
        grid = o.soc_grid
        if o.soc_min < b.soc_min_fraction - 1e-12 or o.soc_max > b.soc_max_fraction + 1e-12:
            raise InputError(self.source, "soc_min/soc_max", [o.soc_min, o.soc_max],
                             f"a SoC grid inside the battery bounds [{b.soc_min_fraction}, {b.soc_max_fraction}]")
        if not grid[0] - 1e-12 <= problem.soc_initial <= grid[-1] + 1e-12:
            raise InputError(problem.source, "soc_initial", problem.soc_initial,
                             f"inside the DP SoC grid [{o.soc_min}, {o.soc_max}]")
        meta: dict[str, Any] = {"solver": "dp", "preset": problem.solver.name,
                                "options": {k: getattr(o, k) for k in DEFAULTS}}
        _check_structure(model)
        N = inputs.n_steps
        ext = model.extended
        G = model.n_gears
        nd = 2 * G if ext else 1
        d0 = (problem.engine_on_initial * G + problem.gear_initial - 1) if ext else 0

        # ---- tabulation -------------------------------------------------------------------
        t0 = time.perf_counter()
        ev = ColumnEvaluator(model, o.codegen, o.threads)
        bt = build_battery_table(model, grid, o.p_levels)
        t_bat = time.perf_counter() - t0
        tab = self._tabulate(problem, ev, d0, (bt.p_lo, bt.p_hi))
        t_tab = time.perf_counter() - t0
        meta["tabulation"] = {"backend": ev.backend, "columns": int(tab["fuel"].size),
                              "battery_table_s": t_bat, "wall_s": t_tab,
                              "per_step_ms": 1e3 * (t_tab - t_bat) / max(N, 1)}

        # ---- backward recursion ---------------------------------------------------------
        t1 = time.perf_counter()
        K = _kernels()
        ns = grid.size
        V = np.full((N + 1, nd, ns), np.inf)
        B = np.zeros((N + 1, nd, 4))  # feasible SoC interval and its end values per (step, state)
        B[:, :, 0], B[:, :, 1], B[:, :, 2:] = np.inf, -np.inf, np.inf
        h = o.soc_step
        vN = o.k_f * (grid - problem.soc_final) ** 2
        lo_n, hi_n = grid[0], grid[-1]
        if o.terminal == "exact":
            band = o.terminal_band if o.terminal_band is not None else min(h, o.terminal_tol)
            lo_n = max(grid[0], problem.soc_final - band)
            hi_n = min(grid[-1], problem.soc_final + band)
            vN = np.where((grid >= lo_n) & (grid <= hi_n), vN, np.inf)
            meta["terminal_band"] = band
        V[N, :, :] = vN
        B[N, :, 0], B[N, :, 1] = lo_n, hi_n
        B[N, :, 2], B[N, :, 3] = o.k_f * (lo_n - problem.soc_final) ** 2, o.k_f * (hi_n - problem.soc_final) ** 2
        exclude = o.constraints == "exclude"
        # steps where no control keeps every bound in any state (the cycle asks for more than
        # the model can deliver) are solved with the K_g penalty of eq. 39 even in exclude mode
        exk = np.where(tab["relaxed"], 0, 1 if exclude else 0).astype(np.uint8)
        kgk = np.where(exk == 1, 0.0, o.k_g)
        relaxed_steps = np.flatnonzero(tab["relaxed"]).tolist()
        meta["relaxed_steps"] = relaxed_steps
        bt_inv_dp = 1.0 / bt.dp
        po, co, to = tab["prev_off"], tab["c_off"], tab["t_off"]
        nthr = o.threads or os.cpu_count() or 1
        if nthr > 1:
            import numba

            numba.set_num_threads(min(nthr, numba.config.NUMBA_NUM_THREADS))
        nblk = nthr  # split the SoC nodes over threads when few states are live
        step_fn = K["backward_step"] if nthr > 1 else K["backward_step_serial"]
        for k in progress(range(N - 1, -1, -1), total=N, desc=f"dp {model.name} backward"):
            step_fn(V[k + 1], B[k + 1], V[k], B[k],
                    tab["prev"][po[k]:po[k + 1]], tab["fuel"][to[k]:to[k + 1]],
                    tab["pb"][to[k]:to[k + 1]], tab["pen"][to[k]:to[k + 1]],
                    tab["nextd"][co[k]:co[k + 1]], bt.soc_next, bt.p0, bt_inv_dp, bt.p_lo, bt.p_hi,
                    grid[0], 1.0 / h, kgk[k], bool(exk[k]), nblk if po[k + 1] - po[k] < nblk else 1)
        meta["recursion_threads"] = nthr
        t_rec = time.perf_counter() - t1
        meta["recursion"] = {"wall_s": t_rec, "per_step_ms": 1e3 * t_rec / max(N, 1)}
        vf = ValueFunction(soc_grid=grid, V=V, bounds=B, extended=ext, n_gears=G,
                           metadata={"model": model.name, "cycle": inputs.cycle_name})

        # ---- forward pass and re-simulation ----------------------------------------------
        t2 = time.perf_counter()
        ctrl, socs, fuel_path, npen, k_stop = K["forward"](
            tab["prev"], tab["prev_off"], tab["nextd"], tab["c_off"], tab["fuel"], tab["pb"], tab["pen"],
            tab["t_off"], V, B, bt.soc_next, bt.p0, bt_inv_dp, bt.p_lo, bt.p_hi, grid[0], 1.0 / h, kgk, exk,
            float(problem.soc_initial), int(d0), tab["gear"], int(problem.gear_initial))
        v0 = vf.value(0, problem.soc_initial, problem.engine_on_initial, problem.gear_initial)
        if np.isfinite(v0) and v0 >= 0.5 * o.k_g:
            # V_0 holds K_g terms: report their count, not a number made of penalties
            meta["dp_cost_kg"] = None
            meta["dp_cost_penalty_terms"] = int(round(v0 / o.k_g))
        else:
            meta["dp_cost_kg"] = v0
        cycle_name = getattr(problem.cycle, "name", inputs.cycle_name)
        if k_stop < N or not np.isfinite(v0):
            why = (f"no control sequence from SoC {problem.soc_initial:.3f} reaches SoC_f = "
                   f"{problem.soc_final:.3f}" + (f" within +-{meta['terminal_band']:.4g}" if o.terminal == "exact" else "")
                   + " while keeping every bound of eq. 39")
            if k_stop < N and np.isfinite(v0):
                why = f"forward pass found no feasible control at step {k_stop}"
            meta["wall_s"] = time.perf_counter() - t_start
            return Result(status="infeasible", method="dp", model=model.name, cycle=cycle_name,
                          summary={"soc_initial": float(problem.soc_initial), "soc_target": float(problem.soc_final),
                                   "distance_km": float(inputs.distance_km), "n_steps": int(N)},
                          metadata=meta, message="dp: " + why), vf
        ci = ctrl + tab["c_off"][:-1]
        U = controls_matrix(model, tab["tau"][ci], tab["en"][ci], tab["gear"][ci])
        meta["dp_path_fuel_kg"] = float(fuel_path)
        meta["dp_path_soc_final"] = float(socs[-1])
        meta["dp_path_penalties"] = int(npen)
        res = result_from_controls(model, inputs, problem.x0(), U, method="dp", cycle=cycle_name,
                                   metadata=meta, soc_target=problem.soc_final)
        meta = res.metadata  # result_from_controls copied it; later entries go to the Result
        meta["forward_resim_s"] = time.perf_counter() - t2
        s = res.summary
        s["dp_predicted_fuel_kg"] = float(fuel_path)
        s["dp_fuel_rel_diff"] = float((s["fuel_kg"] - fuel_path) / max(abs(s["fuel_kg"]), 1e-12))
        msgs = []
        if relaxed_steps:
            res.status = "infeasible"
            msgs.append(f"at steps {relaxed_steps[:8]}{' ...' if len(relaxed_steps) > 8 else ''} no control keeps "
                        "every bound of eq. 39 in any state (the cycle's demand exceeds what the model can deliver); "
                        f"those steps were solved with the K_g penalty and the optimum violates {npen} bounds there")
        elif npen > 0 or (not exclude and v0 >= 0.5 * o.k_g):
            res.status = "infeasible"
            msgs.append(f"the optimum contains {max(npen, int(round(v0 / o.k_g)))} penalty terms of K_g = {o.k_g:g} "
                        "(no control sequence keeps every bound of eq. 39)")
        dev = s["soc_final"] - problem.soc_final
        if abs(dev) > o.terminal_tol:
            res.status = "infeasible"
            msgs.append(f"SoC_f = {problem.soc_final:.4f} not reached: SoC(t_f) = {s['soc_final']:.4f} "
                        f"(|diff| {abs(dev):.4f} > terminal_tol {o.terminal_tol})")
        if msgs:
            res.message = "dp: " + "; ".join(msgs) + ("; " + res.message if res.message else "")
        hit = np.mean((socs <= grid[0] + h) | (socs >= grid[-1] - h))
        if hit > 0:
            meta["notices"] = list(meta.get("notices", [])) + [
                f"the SoC path touches the DP grid edge in {hit:.1%} of steps; widen soc_min/soc_max"]
        meta["wall_s"] = time.perf_counter() - t_start
        s["wall_s"] = meta["wall_s"]
        return res, vf

    # ---- tabulation ----------------------------------------------------------------------
    def _tabulate(self, problem, ev: ColumnEvaluator, d0: int, bt_env=None) -> dict[str, np.ndarray]:
        """Per step: candidate controls, reachable previous discrete states, and the
        SoC-independent outputs on (previous state x control) columns."""
        o = self.options
        model, inputs = problem.model, problem.inputs
        N = inputs.n_steps
        ext = model.extended
        G = model.n_gears
        nx, nu = model.nx, model.nu
        soc_ref = float(problem.soc_final)
        vv = np.ascontiguousarray(inputs.v.T)

        # cheap pass: speed bounds and tau_e,max per (step, en, gear); prev = same (en, gear)
        en_c = np.repeat([0, 1], G * N)
        g_c = np.tile(np.repeat(np.arange(1, G + 1), N), 2)
        k_c = np.tile(np.arange(N), 2 * G)
        n = en_c.size
        X = np.zeros((n, nx))
        X[:, 0] = soc_ref
        if ext:
            X[:, 1] = en_c
            X[np.arange(n), 1 + g_c] = 1.0
        U = np.zeros((n, nu))
        U[:, 1] = en_c
        U[np.arange(n), 1 + g_c] = 1.0
        _, _, _, nspeed, tmax = ev(X, U, vv[k_c])
        speed_ok = (nspeed.reshape(2, G, N) == 0)
        tmax = tmax.reshape(2, G, N)[1]

        nt = o.torque_levels
        exclude = o.constraints == "exclude"
        lv = np.linspace(0.0, 1.0, nt)
        steps = []  # per step: prev states, controls
        prev = np.array([d0], dtype=np.int64)
        for k in range(N):
            goff = np.flatnonzero(speed_ok[0, :, k]) + 1
            gon = np.flatnonzero(speed_ok[1, :, k] & (tmax[:, k] >= 0)) + 1
            if goff.size + gon.size == 0:
                goff = np.arange(1, G + 1)  # nothing passes: keep every gear (penalised or excluded)
            en = np.concatenate([np.zeros(goff.size), np.ones(gon.size * nt)])
            gear = np.concatenate([goff, np.repeat(gon, nt)]).astype(np.int64)
            tau = np.concatenate([np.zeros(goff.size), (tmax[gon - 1, k][:, None] * lv[None, :]).ravel()])
            nextd = (en.astype(np.int64) * G + gear - 1) if ext else np.zeros(gear.size, dtype=np.int64)
            steps.append((prev, en, gear, tau, nextd))
            # superset of the states reachable at k+1 (pruned below once the columns are known)
            prev = np.unique(nextd)

        def columns(k):
            prev, en, gear, tau, _ = steps[k]
            nc, na = gear.size, prev.size
            m = na * nc
            X = np.zeros((m, nx))
            X[:, 0] = soc_ref
            if ext:
                X[:, 1] = np.repeat(prev // G, nc)
                X[np.arange(m), 1 + np.repeat(prev % G + 1, nc)] = 1.0
            U = np.zeros((m, nu))
            U[:, 0] = np.tile(tau, na)
            U[:, 1] = np.tile(en, na)
            U[np.arange(m), 1 + np.tile(gear, na)] = 1.0
            return X, U, np.broadcast_to(vv[k], (m, 3))

        # one batched call per chunk of steps: the per-call cost stays negligible
        fuel_l, pb_l, pen_l = [None] * N, [None] * N, [None] * N
        chunk_cols = 262144
        bar = progress(total=N, desc=f"dp {model.name} tabulation")
        k = 0
        while k < N:
            ks, cols = [], 0
            while k < N and (not ks or cols + steps[k][0].size * steps[k][1].size <= chunk_cols):
                ks.append(k)
                cols += steps[k][0].size * steps[k][1].size
                k += 1
            parts = [columns(q) for q in ks]
            X = np.concatenate([p_[0] for p_ in parts])
            U = np.concatenate([p_[1] for p_ in parts])
            Vc = np.concatenate([p_[2] for p_ in parts])
            fuel, pb, nviol, _, _ = ev(X, U, Vc)
            off = 0
            for q, p_ in zip(ks, parts):
                m = p_[0].shape[0]
                pen_l[q] = nviol[off:off + m].astype(np.uint8)
                fuel_l[q] = fuel[off:off + m].copy()
                pb_l[q] = pb[off:off + m].copy()
                off += m
            bar.update(len(ks))
        bar.close()

        # exclude infeasible columns, except at steps where nothing is feasible (see solve)
        relaxed = np.zeros(N, dtype=bool)
        p_env = (float(np.min(bt_env[0])), float(np.max(bt_env[1])))
        for k in range(N):
            ok = (pen_l[k] == 0) & (pb_l[k] >= p_env[0]) & (pb_l[k] <= p_env[1])
            if not ok.any():
                relaxed[k] = True
            elif exclude:
                fuel_l[k][pen_l[k] > 0] = np.inf

        # drop previous states that no feasible control of the step before leads to
        prev_l, nextd_l, en_l, gear_l, tau_l = [], [], [], [], []
        alive_prev = None
        for k in range(N):
            prev, en, gear, tau, nextd = steps[k]
            nc = gear.size
            if exclude and alive_prev is not None and not relaxed[k]:
                keep = np.isin(prev, alive_prev)
                if not keep.all() and keep.any():
                    rows = np.flatnonzero(keep)
                    prev = prev[rows]
                    sel = (rows[:, None] * nc + np.arange(nc)[None, :]).ravel()
                    fuel_l[k], pb_l[k], pen_l[k] = fuel_l[k][sel], pb_l[k][sel], pen_l[k][sel]
            alive = np.isfinite(fuel_l[k].reshape(prev.size, nc)).any(axis=0) | relaxed[k]
            alive_prev = np.unique(nextd[alive])
            prev_l.append(prev)
            nextd_l.append(nextd)
            en_l.append(en)
            gear_l.append(gear)
            tau_l.append(tau)

        def cat(lst, dtype=None):
            return np.ascontiguousarray(np.concatenate(lst), dtype=dtype)

        def offsets(lst):
            return np.concatenate([[0], np.cumsum([a.size for a in lst])]).astype(np.int64)

        return {"prev": cat(prev_l, np.int64), "prev_off": offsets(prev_l),
                "nextd": cat(nextd_l, np.int64), "c_off": offsets(nextd_l),
                "en": cat(en_l), "gear": cat(gear_l, np.int64), "tau": cat(tau_l),
                "fuel": cat(fuel_l), "pb": cat(pb_l), "pen": cat(pen_l, np.uint8), "t_off": offsets(fuel_l),
                "relaxed": relaxed}
