"""Calibrating an RB+ECMS controller on a cycle with ``scipy.optimize`` (``phev-ocp calibrate ecms``).

The search varies controller options (:data:`PARAMETERS`: ``A_ek``, ``K_SoC``, ``Delta_SoC`` as
the width of ``w``, ``P_on``, ``P_off`` and the PI adaptation's ``T_i`` and ``k_s``) in a box,
each mapped to [0, 1] (log scale for the ones spanning decades), with Nelder-Mead from the
defaults.  Each evaluation is one closed-loop run on the cycle's backward plant.

Objective: the SoC-corrected fuel (eq. 41) with the slope ``Delta_V_f`` measured once, at the
start, over the default controller's ``SoC_R + offsets`` runs, plus a penalty when ``SoC(t_f)``
leaves ``SoC_R +- soc_band`` (charge sustenance is a requirement, not a price) and a large
constant for a run that is not ``ok``:

    ``J = V_f + Delta_V_f (SoC(t_f) - SoC_R) + V_f penalty (max(0, |SoC(t_f) - SoC_R| - band) / band)^2``

(``Delta_V_f = -dV_f/dSoC(t_f) < 0``: a run ending above its reference is credited with the
charge it keeps).

With ``reference="dp"`` the objective is instead the excess over the DP optimum at the run's own
final SoC, the figure ``phev-ocp reproduce table3`` reports: a DP sweep of ``SoC_f`` over
``SoC_R +- band`` (0.01 steps) per cycle, solved once per calibration with the DP preset
``reference_preset`` on the same plant model and inputs, and ``V_f*(SoC(t_f))`` interpolated over
the DP's achieved final SoCs (:func:`phev_ocp.studies.table3.interpolate_optimum`):

    ``J = V_f / V_f*(SoC(t_f)) - 1 + penalty (max(0, |SoC(t_f) - SoC_R| - band) / band)^2``

(the same band penalty, relative to fuel as above; no eq. 41 runs).  Several cycles then combine
as the mean (or, ``aggregate="max"``, the largest) of the cycles' ``J_c``, which are already
relative.

A small problem (a cycle head, two parameters, a few evaluations) runs in seconds; a full
HDUDDS calibration of seven parameters takes about 60-100 runs.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..errors import InputError

#: option -> (lower, upper, log scale, description)
PARAMETERS: dict[str, tuple[float, float, bool, str]] = {
    "a_ek_g_per_kwh": (120.0, 400.0, False, "A_ek, equivalence factor [g/kWh]"),
    "k_soc_w": (1.0e5, 4.0e6, True, "K_SoC, SoC controller gain [W per unit SoC]"),
    "w_width": (0.005, 0.1, True, "Delta_SoC, width of w(e_SoC)"),
    "p_on_w": (30.0e3, 160.0e3, False, "P_on, engine-on threshold [W]"),
    "p_off_w": (2.0e3, 90.0e3, False, "P_off, engine-off threshold [W]"),
    "adapt_ti_s": (50.0, 5000.0, True, "T_i, integral time of the PI adaptation [s]"),
    "adapt_k_s": (0.0, 40.0, False, "k_s, equivalence-factor gain of the PI adaptation [1/SoC]"),
    "stop_delay_s": (0.0, 10.0, False, "time the RB layer asks for electric drive before the engine stops [s]"),
    "start_delay_s": (0.0, 5.0, False, "time the RB layer asks for the engine before it starts [s]"),
}
DEFAULT_PARAMETERS = ("a_ek_g_per_kwh", "k_soc_w", "w_width", "p_on_w", "p_off_w", "adapt_ti_s", "adapt_k_s")
ADAPTATION_ONLY = ("adapt_ti_s", "adapt_k_s")


@dataclass
class Calibration:
    """What a calibration found.

    Attributes
    ----------
    strategy, cycle, model : str
    options : dict
        The controller options of the best point (the preset's ``options``).
    initial_options : dict
        The starting point.
    objective, initial_objective : float
        ``J`` at the best and at the starting point.
    best, initial : dict
        ``fuel_l``, ``soc_final``, ``status``, ``n_saturated_steps`` of those runs.
    delta_v_f_l : float
        The eq. 41 slope used in ``J`` [L per unit SoC].
    n_evaluations : int
    wall_s : float
    history : list of dict
        Every evaluation (options, objective, fuel, SoC(t_f), status; ``excess_pct`` per cycle
        with ``reference="dp"``).
    holdout : dict
        The held-out cycles' runs (with ``excess_pct`` when ``reference="dp"``).
    reference, reference_preset, aggregate : str
        The objective (:func:`calibrate`).
    dp_points : dict
        Per cycle, the DP sweep's ``(SoC_N, V_f*)`` points of ``reference="dp"``.
    """

    strategy: str
    cycle: str
    model: str
    options: dict
    initial_options: dict
    objective: float
    initial_objective: float
    best: dict
    initial: dict
    delta_v_f_l: float
    n_evaluations: int
    wall_s: float
    message: str = ""
    history: list = field(default_factory=list)
    holdout: dict = field(default_factory=dict)
    delta_v_f_l_per_cycle: dict = field(default_factory=dict)
    reference: str = "fuel"
    reference_preset: str = ""
    aggregate: str = "mean"
    dp_points: dict = field(default_factory=dict)

    def preset(self) -> dict:
        """The preset file's content (:mod:`phev_ocp.controllers.presets`)."""
        return {"strategy": self.strategy, "options": dict(self.options),
                "calibration": {"cycle": self.cycle, "model": self.model, "objective_l": self.objective,
                                "fuel_l": self.best["fuel_l"], "soc_final": self.best["soc_final"],
                                **({"delta_v_f_l_per_soc": self.delta_v_f_l} if self.reference == "fuel" else {}),
                                "n_evaluations": self.n_evaluations,
                                "initial_objective_l": self.initial_objective, "optimizer": "Nelder-Mead",
                                "message": self.message,
                                **({"reference": "dp", "reference_preset": self.reference_preset,
                                    "objective_kind": "excess over DP at the run's own SoC(t_f) + band penalty",
                                    "dp_points": self.dp_points}
                                   if self.reference == "dp" else {}),
                                **({"per_cycle": self.best.get("cycles", {}),
                                    **({"delta_v_f_l_per_soc_per_cycle": self.delta_v_f_l_per_cycle}
                                       if self.reference == "fuel" else {}),
                                    "objective": ("mean over the cycles of J_c / J_c(start)" if self.reference == "fuel"
                                                  else f"{self.aggregate} over the cycles of J_c")}
                                   if "," in self.cycle else {}),
                                **({"held_out": self.holdout} if self.holdout else {})}}


def _to_unit(name: str, value: float) -> float:
    lo, hi, log, _ = PARAMETERS[name]
    value = min(max(float(value), lo), hi)
    if log:
        return (math.log(value) - math.log(lo)) / (math.log(hi) - math.log(lo))
    return (value - lo) / (hi - lo)


def _from_unit(name: str, z: float) -> float:
    lo, hi, log, _ = PARAMETERS[name]
    z = min(max(float(z), 0.0), 1.0)
    if log:
        return float(math.exp(math.log(lo) + z * (math.log(hi) - math.log(lo))))
    return float(lo + z * (hi - lo))


def default_value(name: str, controller) -> float:
    """The value a built controller uses for calibration parameter ``name``."""
    o = controller.options
    if name == "a_ek_g_per_kwh":
        return controller.a_ek_kg_per_j * 3.6e6 * 1e3
    if name == "w_width":
        return controller.w_width
    if name in ("k_soc_w", "p_on_w", "p_off_w"):
        return float(getattr(controller.rb, name))
    return float(o[name])


def _cycle_list(cycle) -> list[str]:
    if isinstance(cycle, str):
        return [c.strip() for c in cycle.split(",") if c.strip()]
    return [str(c) for c in cycle]


def calibrate(strategy: str, cycle="hdudds", model: str = "ext-bwd", *,
              parameters: Sequence[str] = DEFAULT_PARAMETERS, base_options: Mapping[str, Any] | None = None,
              soc_initial: float = 0.30, soc_band: float = 0.01, penalty: float = 10.0,
              max_evaluations: int = 80, params=None, inputs=None,
              correction_offsets: Sequence[float] = (-0.02, 0.0, 0.02),
              holdout: Sequence[str] = (), reference: str = "fuel", reference_preset: str = "dp_paper",
              aggregate: str = "mean",
              callback: Callable[[int, dict], None] | None = None) -> Calibration:
    """Search ``parameters`` of controller ``strategy`` on ``cycle`` (see module docstring).

    Parameters
    ----------
    strategy : str
        ``rb-ecms``, ``rb-ecms-gsd`` or ``rb-ecms-ext``.
    cycle : str or sequence of str
        A built-in cycle name or a CSV path, or several (a list, or names separated by commas):
        the objective is then the mean over the cycles of ``J_c / J_c,0`` (each cycle's ``J``
        relative to the starting point's, so a long cycle does not outweigh a short one).
    model : {"bwd", "ext-bwd"}
        The backward plant.
    parameters : sequence of str
        Names of :data:`PARAMETERS` to vary; the others stay at ``base_options`` / defaults.
    base_options : mapping, optional
        Fixed controller options (default ``{"adaptation": "pi"}`` when an adaptation gain is
        searched).
    soc_band, penalty : float
        The charge-sustaining band and the weight of leaving it.
    max_evaluations : int
        Closed-loop evaluations the optimizer may spend (one run per cycle each; the eq. 41
        slope costs ``len(correction_offsets)`` more runs per cycle).
    params, inputs : optional
        A vehicle parameter set and the cycle's external inputs for ``model`` (built when absent;
        ``inputs`` only with one cycle).
    holdout : sequence of str
        Cycles not used by the search; the best point is run on them once and reported
        (:attr:`Calibration.holdout`), the cross-validation figure.
    reference : {"fuel", "dp"}
        The objective: eq. 41-corrected fuel (``fuel``) or the excess over the DP optimum at the
        run's own SoC(t_f) (``dp``; see module docstring).
    reference_preset : str
        The DP solver preset of ``reference="dp"`` (``solvers/NAME.yaml`` or a path).
    aggregate : {"mean", "max"}
        How several cycles' objectives combine with ``reference="dp"``.
    callback : callable, optional
        ``callback(i, record)`` after every evaluation (progress).

    Raises
    ------
    InputError
        An unknown strategy or parameter, or a bad option.
    """
    from scipy.optimize import minimize

    from ..closed_loop import simulate, soc_corrected_fuel
    from ..cycles import load_cycle
    from ..models import build_model
    from ..models.inputs import external_inputs
    from ..params import load_params
    from ..plants.backward import BackwardPlant
    from ..plants.base import State
    from ..registry import CONTROLLERS, load_plugins
    from .ecms import EcmsController

    load_plugins()
    cls = CONTROLLERS.get(strategy, "calibrate", "strategy")
    if not (isinstance(cls, type) and issubclass(cls, EcmsController)) or not cls.tracks_soc_reference:
        raise InputError("calibrate", "strategy", strategy, "an RB+ECMS strategy: rb-ecms, rb-ecms-gsd, rb-ecms-ext")
    names = list(parameters)
    for n in names:
        if n not in PARAMETERS:
            raise InputError("calibrate", "parameters", n, "names of: " + ", ".join(PARAMETERS))
    if not names:
        raise InputError("calibrate", "parameters", "", "at least one of: " + ", ".join(PARAMETERS))
    if reference not in ("fuel", "dp"):
        raise InputError("calibrate", "reference", reference, "fuel or dp")
    if aggregate not in ("mean", "max"):
        raise InputError("calibrate", "aggregate", aggregate, "mean or max")
    cycles = _cycle_list(cycle)
    if not cycles:
        raise InputError("calibrate", "cycle", cycle, "one or more cycle names or CSV paths")
    if inputs is not None and len(cycles) > 1:
        raise InputError("calibrate", "inputs", "given", "inputs of one cycle only (one --cycle)")
    base = dict(base_options or {})
    if any(n in ADAPTATION_ONLY for n in names):
        base.setdefault("adaptation", "pi")
    base.setdefault("soc_reference", soc_initial)
    params = params if params is not None else load_params()
    start = State(float(soc_initial), 0, 1)
    soc_r = float(base["soc_reference"])
    t0 = time.perf_counter()

    dp_refs: dict = {}

    def case(cyc, inp=None):
        """(plant, cycle name) of one cycle; with ``reference="dp"`` its DP sweep too."""
        if inp is None:
            pm = build_model(model, params)
            inp = external_inputs(pm, load_cycle(cyc))
        else:
            pm = build_model(model, params, float(inp.time_s[1] - inp.time_s[0]) if inp.n_steps > 1 else 1.0)
        plant = BackwardPlant(pm, inp)
        if reference == "dp":
            dp_refs[inp.cycle_name] = dp_reference(pm, inp, soc_initial, soc_r, soc_band, reference_preset)
        return plant, inp.cycle_name

    cases = [case(c, inputs) for c in cycles]
    plant_model = cases[0][0].model
    shared = plant_model if cls.model_kind == plant_model.name else None
    first = cls(params=params, options=base, source="calibrate", model=shared)
    ctrl_model = first.model

    def build(opts):
        return cls(params=params, options=opts, source="calibrate", model=ctrl_model)

    def options_at(z) -> dict:
        o = dict(base)
        o.update({n: _from_unit(n, zi) for n, zi in zip(names, z)})
        if "p_on_w" in o or "p_off_w" in o:  # keep P_off below P_on
            p_on = o.get("p_on_w", first.rb.p_on_w)
            p_off = o.get("p_off_w", first.rb.p_off_w)
            if p_off >= 0.95 * p_on:
                o["p_off_w"] = 0.95 * p_on
        return o

    def objective_of(res, slope, name=None) -> float:
        s = res.summary
        if res.status != "ok" or not math.isfinite(s.get("fuel_l", float("nan"))):
            return 1e3
        dev = s["soc_final"] - soc_r
        over = max(0.0, abs(dev) - soc_band) / soc_band
        if reference == "dp":
            excess = excess_over_dp(dp_refs[name], s["fuel_l"], s["soc_final"])
            # no DP optimum to compare with is a failed evaluation, never a NaN in the search
            return float(excess + penalty * over ** 2) if math.isfinite(excess) else 1e3
        return float(s["fuel_l"] - slope * dev + s["fuel_l"] * penalty * over ** 2)

    slopes, r0s = [], []
    for plant, name in cases:
        r0 = simulate(first, plant, start, soc_target=soc_r, desc=f"calibrate: {name} initial run")
        if reference == "dp":  # the DP curve replaces the eq. 41 slope
            slopes.append(0.0)
        else:
            corr = soc_corrected_fuel(lambda sr: build(dict(base, soc_reference=sr)), plant, start, soc_r, r0,
                                      correction_offsets)
            # the marginal fuel of stored charge, dV_f/dSoC(t_f) = -Delta_V_f of eq. 41 (> 0)
            slope = -float(corr["fuel_corr_delta_v_f_l"])
            slopes.append(slope if math.isfinite(slope) and slope > 0 else 0.0)
        r0s.append(r0)
    j0s = [objective_of(r, sl, n) for r, sl, (_, n) in zip(r0s, slopes, cases)]
    # eq. 41 fuels are in litres: relative to the start's, so a long cycle does not outweigh a short
    # one; excesses over DP are relative already
    scale = [j if (0 < j < 1e3 and reference == "fuel") else 1.0 for j in j0s]
    combine = np.max if (aggregate == "max" and reference == "dp") else np.mean
    multi = len(cases) > 1
    history: list[dict] = []

    def evaluate_at(opts) -> tuple[float, list]:
        per = []
        for (plant, name), sl, sc in zip(cases, slopes, scale):
            res = simulate(build(opts), plant, start, soc_target=soc_r,
                           desc=f"calibrate: run {len(history)} {name}")
            per.append((name, res, objective_of(res, sl, name)))
        j = float(combine([pj / sc for (_, _, pj), sc in zip(per, scale)])) if multi else per[0][2]
        return j, per

    def record(opts, j, per) -> dict:
        rec = {"options": {n: opts.get(n) for n in names}, "objective": j,
               "status": "ok" if all(r.status == "ok" for _, r, _ in per) else
               next(r.status for _, r, _ in per if r.status != "ok"),
               "fuel_l": float(sum(r.summary.get("fuel_l", float("nan")) for _, r, _ in per)),
               "soc_final": per[0][1].summary.get("soc_final"),
               "cycles": {name: {"objective": pj, "fuel_l": r.summary.get("fuel_l"),
                                 "soc_final": r.summary.get("soc_final"), "status": r.status,
                                 **({"excess_pct": 100.0 * excess_over_dp(dp_refs[name], r.summary.get("fuel_l"),
                                                                          r.summary.get("soc_final"))}
                                    if name in dp_refs else {})}
                          for name, r, pj in per}}
        history.append(rec)
        if callback is not None:
            callback(len(history), rec)
        return rec

    j0 = float(combine([j / sc for j, sc in zip(j0s, scale)])) if multi else j0s[0]
    record(dict(base), j0, [(name, r, j) for (_, name), r, j in zip(cases, r0s, j0s)])
    z0 = np.array([_to_unit(n, default_value(n, first)) for n in names])

    def f(z):
        opts = options_at(z)
        j, per = evaluate_at(opts)
        return record(opts, j, per)["objective"]

    step = 0.15
    simplex = np.vstack([z0] + [np.clip(z0 + step * np.eye(len(names))[i] * (1 if z0[i] < 0.8 else -1), 0, 1)
                                for i in range(len(names))])
    opt = minimize(f, z0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * len(names),
                   options={"maxfev": int(max_evaluations), "initial_simplex": simplex, "xatol": 2e-3,
                            "fatol": 1e-4})
    best = min(history[1:] or history, key=lambda r: r["objective"])
    if best["objective"] >= j0:  # nothing better than the start
        best, best_opts = history[0], dict(base)
    else:
        best_opts = dict(base, **best["options"])
    full = {n: (float(best_opts[n]) if n in best_opts else default_value(n, first)) for n in names}
    best_opts.update(full)
    held = {}
    for hc in _cycle_list(list(holdout)):
        plant, name = case(hc)
        res = simulate(build(best_opts), plant, start, soc_target=soc_r, desc=f"calibrate: held-out {name}")
        held[name] = {"fuel_l": res.summary.get("fuel_l"), "soc_final": res.summary.get("soc_final"),
                      "status": res.status, "n_engine_on": res.summary.get("n_engine_on")}
        if name in dp_refs:
            held[name]["excess_pct"] = 100.0 * excess_over_dp(dp_refs[name], res.summary.get("fuel_l"),
                                                              res.summary.get("soc_final"))
    best_opts.pop("soc_reference", None)
    r_init = history[0]
    return Calibration(strategy=strategy, cycle=",".join(n for _, n in cases), model=plant_model.name,
                       options=best_opts, initial_options={n: default_value(n, first) for n in names},
                       objective=best["objective"], initial_objective=j0,
                       best={"fuel_l": best["fuel_l"], "soc_final": best["soc_final"], "status": best["status"],
                             "cycles": best["cycles"]},
                       initial={"fuel_l": r_init["fuel_l"], "soc_final": r_init["soc_final"],
                                "status": r_init["status"], "cycles": r_init["cycles"]},
                       delta_v_f_l=-slopes[0], n_evaluations=len(history), wall_s=time.perf_counter() - t0,
                       message=str(opt.message), history=history, holdout=held,
                       delta_v_f_l_per_cycle={n: -sl for (_, n), sl in zip(cases, slopes)},
                       reference=reference, aggregate=aggregate, reference_preset=reference_preset if reference == "dp" else "",
                       dp_points={n: [list(p) for p in r["points"]] for n, r in dp_refs.items()})


def dp_reference(model, inputs, soc_initial: float, soc_reference: float, soc_band: float,
                 preset: str = "dp_paper") -> dict:
    """The DP optimum ``V_f*`` over ``SoC_f`` on one cycle: a sweep over ``SoC_R +- band`` (the
    grid of :func:`phev_ocp.studies.table3.sweep_targets`) with DP preset ``preset`` from the
    closed loops' start (engine off, gear 1), on the same model and external inputs.

    A target no sequence reaches within every bound is solved again with eq. 39's penalty, as
    ``reproduce table3`` does.  Returns ``{"points": [(SoC_N, V_f*), ...], "runs": [...]}``.
    """
    from ..problem import Problem, load_solver_preset, make_solver
    from ..registry import SOLVERS
    from ..studies.table3 import sweep_targets

    slv_preset = load_solver_preset(preset, source="calibrate --reference-preset")
    prob = Problem(name=f"calibrate_{inputs.cycle_name}", source="calibrate", cycle=None, model=model,
                   inputs=inputs, soc_initial=float(soc_initial), soc_final=float(soc_reference),
                   solver=slv_preset)
    solvers = [make_solver(prob)]
    if slv_preset.options.get("constraints", "exclude") != "penalty":
        solvers.append(SOLVERS.get(slv_preset.method).from_options(
            {**slv_preset.options, "constraints": "penalty"}, slv_preset.source))
    points, runs = [], []
    # the band's edges and its middle: runs outside the band are priced by the band penalty, so the
    # curve's linear extension beyond them is enough
    for sf in sweep_targets([soc_reference - soc_band, soc_reference + soc_band], soc_reference):
        for slv in solvers:
            res = slv.solve(prob.with_soc_final(sf))
            if "fuel_l" in res.summary and res.trajectory:
                points.append((float(res.summary["soc_final"]), float(res.summary["fuel_l"])))
                break
        runs.append({"soc_f_target": sf, "status": res.status, "fuel_l": res.summary.get("fuel_l"),
                     "soc_final": res.summary.get("soc_final")})
    return {"points": points, "runs": runs}


def excess_over_dp(ref: dict, fuel_l, soc_final) -> float:
    """``V_f / V_f*(SoC(t_f)) - 1`` against a :func:`dp_reference` curve (nan without one)."""
    from ..studies.table3 import interpolate_optimum

    if fuel_l is None or soc_final is None or not math.isfinite(float(fuel_l)):
        return float("nan")
    opt, _ = interpolate_optimum(ref["points"], float(soc_final))
    return float(fuel_l) / opt - 1.0 if math.isfinite(opt) and opt > 0 else float("nan")
