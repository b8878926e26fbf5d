"""numba kernels of the receding-horizon DP (:mod:`.receding`): one Bellman step on a window of
the SoC grid, and the first step evaluated at the actual (off-grid) state.

Like :mod:`.kernels` they only do bookkeeping on tabulated model outputs (fuel, battery power,
violated-bound counts per column; the battery table's ``soc_next`` and feasible power interval)
and hold no equation of the model.  The off-grid helpers (``_control_at``, ``_p_index``) are
the full DP's own, so the first step of a horizon DP with ``H = N`` makes the
same choice as the full DP's forward pass.

A window is a contiguous run of SoC nodes ``[off, off + n)`` of the global grid; a value row
holds the cost-to-go on its window only (+inf: unreachable).  Landing outside the next window is
excluded: the windows are sized to hold every SoC reachable from the actual state.
"""
from __future__ import annotations

import numpy as np

from . import kernels as _dp

_KERNELS: dict = {}


def prange(*args):  # replaced by numba.prange when the kernels are compiled
    return range(*args)


def _interp_window(vrow, off, n, sn, s0, inv_hs):
    """Linear interpolation of a windowed value row at ``sn``; +inf outside the window or next
    to an unreachable node."""
    t = (sn - s0) * inv_hs - off
    if t < -1e-9 or t > n - 1 + 1e-9:
        return np.inf
    if t < 0.0:
        t = 0.0
    m = int(t)
    if m > n - 2:
        m = n - 2
    if m < 0:  # a one-node window
        return vrow[0]
    vl = vrow[m]
    vr = vrow[m + 1]
    if vl == np.inf or vr == np.inf:
        return np.inf
    return vl + (t - m) * (vr - vl)


def _window_step(vnext, noff, vout, ooff, prev, fuel, pb, pen, nextd, bt, bt_p0, bt_inv_dp, p_lo, p_hi,
                 s0, inv_hs, kg, exclude):
    """``vout[a, i] = min_c fuel + kg pen + vnext[nextd[c]](soc_next)`` on the window of ``vout``
    (nodes ``ooff + i``) for every previous discrete state ``d`` in ``prev`` (row ``d`` of the columns, every mode tabulated).

    ``exclude``: infeasible columns (fuel +inf), battery powers outside the node's feasible
    interval and landings outside the next window are skipped; otherwise (a step nothing can
    serve) each costs ``kg`` and the landing is clamped to the next window.
    """
    na = prev.size
    nc = nextd.size
    n_out = vout.shape[1]
    n_next = vnext.shape[1]
    npn = bt.shape[0]
    for a in prange(na):
        d = prev[a]
        best = vout[d]
        for i in range(n_out):
            best[i] = np.inf
        for c in range(nc):
            f = fuel[d * nc + c]
            if f == np.inf:
                continue
            base = f
            if not exclude:
                base += kg * pen[d * nc + c]
            p = pb[d * nc + c]
            j, w, pout = _p_index(p, bt_p0, bt_inv_dp, npn)
            if pout > 0:
                if exclude:
                    continue
                base += kg
            vrow = vnext[nextd[c]]
            r0 = bt[j]
            r1 = bt[j + 1]
            for i in range(n_out):
                g = ooff + i
                extra = 0.0
                if p < p_lo[g] or p > p_hi[g]:
                    if exclude:
                        continue
                    extra = kg
                sn = r0[g] + w * (r1[g] - r0[g])
                t = (sn - s0) * inv_hs - noff
                if t < 0.0 or t > n_next - 1:
                    if exclude:
                        continue
                    extra += kg
                    t = min(max(t, 0.0), n_next - 1.0)
                m = int(t)
                if m > n_next - 2:
                    m = n_next - 2
                if m < 0:
                    v = vrow[0]
                else:
                    vl = vrow[m]
                    vr = vrow[m + 1]
                    if vl == np.inf or vr == np.inf:
                        continue
                    v = vl + (t - m) * (vr - vl)
                cost = base + extra + v
                if cost < best[i]:
                    best[i] = cost


def _first_step(soc, a, fuel, pb, pen, nextd, vnext, noff, bt, bt_p0, bt_inv_dp, p_lo, p_hi, s0, inv_hs,
                kg, exclude, out_cost, out_soc):
    """Cost of every control of row ``a`` at the actual (off-grid) ``soc``: fuel (+ penalties)
    plus the next window's cost-to-go at the control's SoC; +inf where excluded."""
    nc = nextd.size
    ns = bt.shape[1]
    npn = bt.shape[0]
    n_next = vnext.shape[1]
    for c in range(nc):
        out_cost[c] = np.inf
        out_soc[c] = soc
        f, npc, sn = _control_at(soc, a * nc + c, fuel, pb, pen, bt, bt_p0, bt_inv_dp, p_lo, p_hi,
                                 s0, inv_hs, ns, npn, exclude)
        if f == np.inf:
            continue
        out_soc[c] = sn
        v = _interp_window(vnext[nextd[c]], noff, n_next, sn, s0, inv_hs)
        if v == np.inf and not exclude:
            t = min(max((sn - s0) * inv_hs - noff, 0.0), n_next - 1.0)
            v = _interp_window(vnext[nextd[c]], noff, n_next, s0 + (noff + t) / inv_hs, s0, inv_hs)
            npc += 1
        out_cost[c] = f + kg * npc + v


def kernels() -> dict:
    """The compiled kernels (compiled on first use): ``window_step``, ``window_step_serial``,
    ``first_step``."""
    if _KERNELS:
        return _KERNELS
    import numba as nb

    _dp.kernels()  # the full DP's off-grid helpers, compiled
    g = globals()
    g["prange"] = nb.prange
    for name in ("_p_index", "_control_at"):
        g[name] = getattr(_dp, name)
    g["_interp_window"] = nb.njit(inline="always", cache=True)(g["_interp_window"])
    g["_window_step_serial"] = nb.njit(cache=True)(g["_window_step"])
    g["_window_step"] = nb.njit(parallel=True, cache=True)(g["_window_step"])
    g["_first_step"] = nb.njit(cache=True)(g["_first_step"])
    _KERNELS.update(window_step=g["_window_step"], window_step_serial=g["_window_step_serial"],
                    first_step=g["_first_step"])
    return _KERNELS
