"""The ``nlp`` horizon solver of the ``mpc`` controller: the horizon OCP of
:mod:`phev_ocp.ocp.horizon` solved by IPOPT every step, built once.

* **Relaxed beyond the first step.**  Engine status and gear weights are variables in [0, 1]
  over the whole horizon (``kind: relaxed``, perspective fuel); EXT-BWD's transient terms are
  dropped in the relaxation (``rc_scale = dyn_loss_scale = engine_inertia_scale = 0`` in ``p``,
  as ``nlp-relaxed``'s default, docs/nlp.md), so the relaxation converges like BWD's.
* **Warm start by shifting**: the previous solution moved one step on
  (:meth:`~phev_ocp.ocp.horizon.HorizonSolution.shifted`), multipliers included.
* **Integers by the costate Viterbi, transients back in.**  The relaxed solution's SoC path and
  costate price every (previous mode, mode, torque level) transition of the horizon on the full
  model (:func:`phev_ocp.methods.nlp_sequence.costate_mode_sequence`, EXT-BWD's engine-start and
  shift terms included); the Viterbi's mode sequence is fixed and the horizon OCP solved again in
  the torques alone on the full model (``kind: fixed``, transients kept).
* **First step rounded and checked on the model.**  Step 0 takes the fixed OCP's mode; its torque
  is the candidate (:func:`phev_ocp.models.modes.candidates`) that minimises
  ``fuel - lambda_0 SoC_1`` with the fixed OCP's costate ``lambda_0``, evaluated with the full
  model from the actual state on the same tabulation as the DP solver.  The other modes follow,
  by the same price, in case the model rejects this one.  If an OCP fails, the previous stage's
  price is used (the relaxed costate, or the terminal's price).
"""
from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from ..methods.dp.receding import TerminalCost, first_step_order
from ..ocp.horizon import Terminal, horizon_ocp

TRANSIENT_SCALES = ("rc_scale", "dyn_loss_scale", "engine_inertia_scale")


class NlpHorizon:
    """The relaxed horizon OCP of one model and H, and its first-step recovery (module doc).

    Parameters
    ----------
    model : Model
    H : int
    terminal : TerminalCost
        Mapped to the OCP's terminal term: a table (lowest over modes) if there is one, else the
        quadratic if it has a weight, else the linear price.
    p : ndarray
        The model's run-time parameters.
    max_iter : int
    warm_start : bool
    """

    def __init__(self, model, H: int, terminal: TerminalCost, p, max_iter: int = 200, warm_start: bool = True,
                 n_tau: int = 9):
        t0 = time.perf_counter()
        self.model, self.H, self.terminal = model, int(H), terminal
        self.p = np.asarray(p, float)
        names = [e[0] for e in model.signature.p]
        self.p_relaxed = self.p.copy()
        if model.extended:
            for n in TRANSIENT_SCALES:
                self.p_relaxed[names.index(n)] = 0.0
        if terminal.table is not None:
            self.kind = "table"
            self.nodes = np.asarray(terminal.table.soc_nodes, float)
        elif terminal.weight_kg > 0:
            self.kind = "quadratic"
        else:
            self.kind = "linear"
        tkw = {"terminal": self.kind, "table_nodes": self.nodes.size if self.kind == "table" else 0}
        self.ocp = horizon_ocp(model, self.H, "relaxed", **tkw)
        self.fixed_ocp = horizon_ocp(model, self.H, "fixed", **tkw)
        self.n_tau = int(n_tau)
        self.warm = bool(warm_start)
        ip = {"print_level": 0, "sb": "yes", "max_iter": int(max_iter)}
        self.opts_cold = {"ipopt": dict(ip), "print_time": False}
        self.opts_warm = {"ipopt": dict(ip, warm_start_init_point="yes", mu_init=1e-4), "print_time": False}
        from ..plants.base import Packer

        self._pack = Packer(model.encoder)
        self.build_s = time.perf_counter() - t0
        self.reset()

    def reset(self) -> None:
        self.previous = None

    def ocp_terminal(self, k_end: int) -> Terminal:
        """The OCP's terminal term of a horizon ending at step ``k_end``."""
        t = self.terminal
        if self.kind == "table":
            vals = t.values(self.nodes, t.table.n_modes, k_end).min(axis=0)
            return Terminal.table(self.nodes, vals)
        if self.kind == "quadratic":
            # -price SoC is not representable next to the quadratic: fold it into the target
            # (-p s + w (s - r)^2 = w (s - r - p / 2w)^2 + const)
            ref = t.soc_reference + t.price_kg_per_soc / (2.0 * t.weight_kg)
            return Terminal.quadratic(ref, t.weight_kg)
        return Terminal.linear(t.price_kg_per_soc)

    def solve(self, state, v: np.ndarray, k_end: int, warm=None):
        """The relaxed horizon from ``state`` (warm start: ``warm``, a shifted solution)."""
        x0 = self._pack.x(state)
        return self.ocp.solve(x0, v, self.ocp_terminal(k_end), warm_start=warm, p_model=self.p_relaxed,
                              options=self.opts_warm if warm is not None else self.opts_cold,
                              desc="mpc nlp horizon")

    def first_step(self, dp, state, v: np.ndarray, k_end: int):
        """Solve (relaxed), fix the integers (costate Viterbi), solve again (fixed, full model), round
        and price the first step: ``(order, table, cost, info)`` as the DP solver's plan."""
        from ..methods.nlp_sequence import costate_mode_sequence

        H = self.H
        x0 = self._pack.x(state)
        warm = self.previous.shifted(1) if (self.warm and self.previous is not None) else None
        sol = self.solve(state, v, k_end, warm)
        ok = sol.success or sol.stats.get("return_status") in ("Solved_To_Acceptable_Level",
                                                                 "Maximum_Iterations_Exceeded")
        price0 = self.terminal.price_kg_per_soc if self.terminal.price_kg_per_soc > 0 else 3.7
        if ok:
            self.previous = sol
            lam = np.maximum(np.asarray(sol.costate_kg_per_soc, float), 0.0)
            soc_traj = np.concatenate([[state.soc], np.asarray(sol.blocks["soc"], float)[:-1]])
        else:  # no usable relaxed solution: the terminal's own price along a flat SoC
            self.previous = None
            lam, soc_traj = np.full(H, price0), np.full(H, float(state.soc))
        gear_seq, en_seq, vinfo = costate_mode_sequence(self.model, SimpleNamespace(v=np.asarray(v, float)), soc_traj,
                                                        lam, H, x0=x0, n_tau=self.n_tau, threads=1)
        fsol = self.fixed_ocp.solve(x0, v, self.ocp_terminal(k_end),
                                    warm_start={"tau_eR_nm": np.asarray(vinfo["tau_eR_nm"], float),
                                                "soc": soc_traj}, p_model=self.p, fixed=(en_seq, gear_seq),
                                    options=self.opts_cold, desc="mpc nlp horizon (fixed)")
        fixed_ok = fsol.success or fsol.stats.get("return_status") == "Solved_To_Acceptable_Level"
        lam0 = float(fsol.costate_kg_per_soc[0]) if fixed_ok else float(lam[0])
        en, gear = int(en_seq[0]), int(gear_seq[0])
        plan = dp.solve(state.soc, state.engine_on_prev, state.gear_prev, v[:, :1], TerminalCost(price_kg_per_soc=lam0))
        tab, cost = plan.table, plan.cost_kg
        order = first_step_order(cost, tab.gear, int(state.gear_prev))
        rounded = (tab.en[order] == en) & (tab.gear[order] == gear) & np.isfinite(cost[order])
        order = np.concatenate([order[rounded], order[~rounded]])
        info = {"iterations": sol.stats.get("iter_count"), "nlp_status": sol.stats.get("return_status"),
                "fixed_iterations": fsol.stats.get("iter_count"), "fixed_status": fsol.stats.get("return_status"),
                "costate_kg_per_soc": lam0, "warm": warm is not None}
        return order, tab, cost, info
