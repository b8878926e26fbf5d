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
        Every evaluation (options, objective, fuel, SoC(t_f), status).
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

    def preset(self) -> dict:
        """The preset file's content (:mod:`phev_ocp.controllers.presets`)."""
        return {"strategy": self.strategy, "options": dict(self.options),
                "calibration": {"cycle": self.cycle, "model": self.model, "objective_l": self.objective,
                                "fuel_l": self.best["fuel_l"], "soc_final": self.best["soc_final"],
                                "delta_v_f_l_per_soc": self.delta_v_f_l, "n_evaluations": self.n_evaluations,
                                "initial_objective_l": self.initial_objective, "optimizer": "Nelder-Mead",
                                "message": self.message}}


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


def calibrate(strategy: str, cycle: str = "hdudds", model: str = "ext-bwd", *,
              parameters: Sequence[str] = DEFAULT_PARAMETERS, base_options: Mapping[str, Any] | None = None,
              soc_initial: float = 0.30, soc_band: float = 0.01, penalty: float = 10.0,
              max_evaluations: int = 80, params=None, inputs=None,
              correction_offsets: Sequence[float] = (-0.02, 0.0, 0.02),
              callback: Callable[[int, dict], None] | None = None) -> Calibration:
    """Search ``parameters`` of controller ``strategy`` on ``cycle`` (see module docstring).

    Parameters
    ----------
    strategy : str
        ``rb-ecms``, ``rb-ecms-gsd`` or ``rb-ecms-ext``.
    cycle : str
        A built-in cycle name or a CSV path.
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
        Closed-loop runs the optimizer may spend (the eq. 41 slope costs ``len(correction_offsets)``
        more).
    params, inputs : optional
        A vehicle parameter set and the cycle's external inputs for ``model`` (built when absent).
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
    base = dict(base_options or {})
    if any(n in ADAPTATION_ONLY for n in names):
        base.setdefault("adaptation", "pi")
    base.setdefault("soc_reference", soc_initial)
    params = params if params is not None else load_params()
    plant_model = build_model(model, params) if inputs is None else None
    if inputs is None:
        inputs = external_inputs(plant_model, load_cycle(cycle))
    else:
        plant_model = build_model(model, params, float(inputs.time_s[1] - inputs.time_s[0]) if inputs.n_steps > 1
                                  else 1.0)
    shared = plant_model if cls.model_kind == plant_model.name else None
    plant = BackwardPlant(plant_model, inputs)
    start = State(float(soc_initial), 0, 1)
    soc_r = float(base["soc_reference"])
    t0 = time.perf_counter()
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

    r0 = simulate(first, plant, start, soc_target=soc_r, desc="calibrate: initial run")
    corr = soc_corrected_fuel(lambda sr: build(dict(base, soc_reference=sr)), plant, start, soc_r, r0,
                              correction_offsets)
    # the marginal fuel of stored charge, dV_f/dSoC(t_f) = -Delta_V_f of eq. 41 (> 0)
    slope = -float(corr["fuel_corr_delta_v_f_l"])
    if not math.isfinite(slope) or slope <= 0:
        slope = 0.0
    history: list[dict] = []

    def objective_of(res) -> float:
        s = res.summary
        if res.status != "ok" or not math.isfinite(s.get("fuel_l", float("nan"))):
            return 1e3
        dev = s["soc_final"] - soc_r
        over = max(0.0, abs(dev) - soc_band) / soc_band
        return float(s["fuel_l"] - slope * dev + s["fuel_l"] * penalty * over ** 2)

    def record(opts, res, j) -> dict:
        rec = {"options": {n: opts.get(n) for n in names}, "objective": j, "status": res.status,
               "fuel_l": res.summary.get("fuel_l"), "soc_final": res.summary.get("soc_final")}
        history.append(rec)
        if callback is not None:
            callback(len(history), rec)
        return rec

    j0 = objective_of(r0)
    record(dict(base), r0, j0)
    z0 = np.array([_to_unit(n, default_value(n, first)) for n in names])

    def f(z):
        opts = options_at(z)
        res = simulate(build(opts), plant, start, soc_target=soc_r, desc=f"calibrate: run {len(history)}")
        return record(opts, res, objective_of(res))["objective"]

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
    best_opts.pop("soc_reference", None)
    return Calibration(strategy=strategy, cycle=inputs.cycle_name, model=plant_model.name, options=best_opts,
                       initial_options={n: default_value(n, first) for n in names}, objective=best["objective"],
                       initial_objective=j0,
                       best={"fuel_l": best["fuel_l"], "soc_final": best["soc_final"], "status": best["status"]},
                       initial={"fuel_l": r0.summary["fuel_l"], "soc_final": r0.summary["soc_final"],
                                "status": r0.status},
                       delta_v_f_l=-slope, n_evaluations=len(history), wall_s=time.perf_counter() - t0,
                       message=str(opt.message), history=history)
