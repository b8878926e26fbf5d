"""Closed-loop simulation: a controller drives a plant (``phev-ocp simulate``).

At every step the controller sees the plant's named state (SoC, previous engine status and gear,
and whatever more the plant has) and a :class:`~phev_ocp.controllers.base.Preview` of the next
``controller.horizon`` steps of external inputs, decides an
:class:`~phev_ocp.plants.base.Action`, and the plant advances and reports what happened.  The
Result is built from the plant's log (:func:`phev_ocp.results.result_from_log`), so its
trajectory and summary have the format of every other method's Result and the physics of the
plant.  For a :class:`~phev_ocp.plants.backward.BackwardPlant` the log equals the open-loop
re-simulation of the same controls (:func:`phev_ocp.results.result_from_controls`).

SoC-corrected fuel (eq. 41)
---------------------------
``V_f,corr = V_f + Delta_V_f (SoC(t_f) - SoC_R)`` with ``Delta_V_f = -dV_f/dSoC(t_f)``: the
slope of a least-squares line through ``(SoC(t_f), V_f)`` of extra closed-loop runs that differ
only in the SoC reference, ``SoC_R + offsets`` (default offsets -0.04, -0.02, 0, +0.02, +0.04;
same initial SoC, same cycle).  A run that ends above its target has spent fuel on charge it
keeps, and is credited with it.  It costs ``len(offsets)`` extra simulations; it is on by
default in ``phev-ocp simulate`` and ``--set fuel_correction=false`` skips it.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .controllers.base import Preview, Run, model_p_vector
from .errors import InputError
from .plants.backward import BackwardPlant
from .plants.base import PlantLog, State
from .progress import note, progress
from .results import Result, result_from_log

DEFAULT_CORRECTION_OFFSETS = (-0.04, -0.02, 0.0, 0.02, 0.04)
SIM_KEYS = {
    "fuel_correction": "true or false (eq. 41 correction, default true; costs extra runs)",
    "fuel_correction_offsets": "a list of SoC_R offsets, e.g. [-0.04, 0, 0.04]",
    "engine_on_initial": "0 or 1",
    "gear_initial": "a gear number",
    "max_speed_deficit_kmh": "the largest lag behind the cycle's speed with which a run is ok, km/h >= 0 (default 2)",
    "plant_codegen": "true or false (the forward plant's interval compiled to C, default true; false: "
                     "CasADi's virtual machine, no compilation, ~10x slower)",
}


def simulate(controller, plant, initial_state: State, *, method: str | None = None,
             soc_target: float | None = None, metadata: Mapping[str, Any] | None = None,
             desc: str | None = None, feasibility_tol: float = 1e-6) -> Result:
    """Run ``controller`` in closed loop on ``plant`` and build the Result from the plant's log.

    Parameters
    ----------
    controller : Controller
        ``reset(state)``, ``step(state, preview) -> Action``, ``horizon``, ``dt_s``.
    plant : Plant
        E.g. :class:`~phev_ocp.plants.backward.BackwardPlant`; it advances by the controller's
        ``dt_s`` per step.
    initial_state : State
        The plant's state at the start (``soc``, ``engine_on_prev``, ``gear_prev``).
    method : str, optional
        The Result's method (default: the controller's name).
    soc_target : float, optional
        Recorded in the summary.
    feasibility_tol : float
        A step whose reported margins fall below ``-feasibility_tol`` counts as violating.

    Returns
    -------
    Result
        Status ``infeasible`` where the plant reports a violated bound; ``summary`` has
        ``n_violating_steps``, ``metadata`` the controller's step times and modes.

    Raises
    ------
    InputError
        The controller's and the plant's control intervals differ.
    """
    info = plant.info
    if abs(float(controller.dt_s) - info.dt_s) > 1e-12:
        raise InputError("simulate", "plant time step", info.dt_s,
                         f"the controller's control interval {float(controller.dt_s):g} s")
    horizon = int(controller.horizon)
    # a controller may bring its own preview source (controllers/preview.py); default: perfect
    preview_of = getattr(controller, "preview_source", None) or Preview.of
    state = plant.reset(initial_state)
    bind = getattr(controller, "bind_plant", None)
    if bind is not None:  # a controller that checks its actions against the plant's bounds
        bind(plant)
    controller.reset(state)
    log = PlantLog(info, state)
    n = info.n_steps
    step_s = np.zeros(n)
    modes: dict[str, int] = {}
    name = method or getattr(controller, "name", type(controller).__name__)
    for k in progress(range(n), desc=desc or f"simulate {name}"):
        preview = preview_of(plant.inputs, k, horizon)
        t0 = time.perf_counter()
        a = controller.step(state, preview)
        step_s[k] = time.perf_counter() - t0
        modes[a.mode] = modes.get(a.mode, 0) + 1
        report = plant.advance(state, a, k)
        log.append(report)
        state = report.state
    meta = {
        "controller": name,
        "controller_options": _jsonable_options(getattr(controller, "options", {})),
        "step_time_ms_median": float(np.median(step_s) * 1e3) if n else 0.0,
        "step_time_ms_max": float(np.max(step_s) * 1e3) if n else 0.0,
        "controller_time_s": float(step_s.sum()),
        "modes": modes,
        **dict(metadata or {}),
    }
    res = result_from_log(log, method=name, metadata=meta, soc_target=soc_target, feasibility_tol=feasibility_tol)
    # A causal controller can meet steps it cannot serve from the state it is in (e.g. a torque
    # surge right after an electric-drive step on EXT-BWD: an engine start or shift cuts the
    # engine torque by r_c).  The plant then delivers what it can and reports the step as
    # saturated (plants/saturation.py); a bound it reports violated is counted here, and the
    # Result says "infeasible".
    res.summary["n_violating_steps"] = int(np.sum(log.violating_steps(feasibility_tol)))
    cols = log.columns()
    if "torque_deficit_nm" in cols:
        cut = np.flatnonzero(np.asarray(cols["torque_deficit_nm"]) > 0)
        res.metadata["plant_saturated_steps"] = [
            {"step": int(k), "torque_deficit_nm": float(cols["torque_deficit_nm"][k]),
             "speed_lag_kmh": float(cols["speed_lag_kmh"][k])} for k in cut]
        if cut.size:
            res.metadata.setdefault("notices", []).append(
                f"{info.cycle}: {cut.size} steps the applied action could not deliver from the plant's state; "
                f"the plant cut the wheel torque (largest lag {float(np.max(cols['speed_lag_kmh'])):.2f} km/h, "
                f"steps {', '.join(str(int(k)) for k in cut[:10])}{' ...' if cut.size > 10 else ''})")
    return res


def _jsonable_options(opts: Mapping[str, Any]) -> dict:
    out = {}
    for k, v in dict(opts).items():
        if isinstance(v, (list, np.ndarray)) and len(v) > 20:
            out[k] = f"<{len(v)} values>"
        else:
            out[k] = v
    return out


def soc_corrected_fuel(make_controller: Callable[[float], Any], plant, initial_state: State,
                       soc_reference: float, result: Result,
                       offsets: Sequence[float] = DEFAULT_CORRECTION_OFFSETS) -> dict:
    """Eq. 41 for ``result`` from a regression over runs with ``SoC_R + offsets``.

    Returns
    -------
    dict
        ``fuel_corr_l``, ``fuel_corr_delta_v_f_l`` (``Delta_V_f`` of eq. 41, L per unit SoC) and
        the regression points.
    """
    pts = []
    for d in offsets:
        r = simulate(make_controller(soc_reference + d), plant, initial_state, desc=f"eq. 41 run SoC_R{d:+.3f}")
        pts.append((float(r.summary["soc_final"]), float(r.summary["fuel_l"]), float(soc_reference + d)))
    s = np.array([q[0] for q in pts])
    vf = np.array([q[1] for q in pts])
    if np.ptp(s) < 1e-9:
        slope = float("nan")
    else:
        slope = float(np.polyfit(s, vf, 1)[0])
    delta_v_f = -slope
    corr = float(result.summary["fuel_l"] + delta_v_f * (result.summary["soc_final"] - soc_reference))
    return {"fuel_corr_l": corr, "fuel_corr_delta_v_f_l": delta_v_f, "fuel_corr_soc_reference": soc_reference,
            "fuel_corr_points": [{"soc_reference": q[2], "soc_final": q[0], "fuel_l": q[1]} for q in pts]}


# ------------------------------------------------------------------------------------------
def split_sets(sets: Mapping[str, Any]) -> tuple[dict, dict, dict, dict]:
    """``--set`` keys -> (vehicle param overrides, run-time p, simulation keys, controller options).

    ``params.GROUP.KEY=V`` overrides a vehicle parameter (plant and controller), ``p.NAME=V`` a
    run-time model parameter (plant, and the controller model where it has it), the keys of
    ``SIM_KEYS`` steer the simulation; every other key is a controller option.
    """
    par, pp, sim, ctrl = {}, {}, {}, {}
    for k, v in sets.items():
        if k.startswith("params."):
            par[k.split(".", 1)[1]] = v
        elif k.startswith("p."):
            pp[k.split(".", 1)[1]] = v
        elif k in SIM_KEYS:
            sim[k] = v
        else:
            ctrl[k] = v
    return par, pp, sim, ctrl


def simulate_strategy(strategy: str, plant: str = "ext-bwd", cycle: str = "hdudds", soc_initial: float = 0.30,
                      sets: Mapping[str, Any] | None = None, *, source: str = "simulate()") -> Result:
    """A registered controller in closed loop on a backward plant, from ``--set``-style keys.

    Parameters
    ----------
    strategy : str
        A name of :data:`phev_ocp.registry.CONTROLLERS`.
    plant : {"bwd", "ext-bwd", "fwd"}
        The plant (:data:`phev_ocp.plants.PLANT_NAMES`); for ``fwd`` the controller plans on its
        own kind of backward model.
    cycle : str
        A built-in cycle name or a CSV path.
    soc_initial : float
        Initial SoC, and SoC_R unless ``soc_reference`` is set.
    sets : mapping, optional
        The keys of ``phev-ocp simulate --set`` (:func:`split_sets`), values already parsed.
    source : str
        Named in error messages.

    Returns
    -------
    Result
        With ``wall_s`` and, unless ``fuel_correction`` is false, eq. 41's ``fuel_corr_l``.  When
        ``ecms-dp-lambda``'s DP finds no path, a ``failed`` Result.
    """
    from .controllers.ecms import controller_model
    from .cycles import load_cycle
    from .models import build_model
    from .models.inputs import DEFAULT_SPEED_DEFICIT_TOL_KMH, external_inputs
    from .params import load_params
    from .registry import CONTROLLERS, load_plugins

    load_plugins()
    cls = CONTROLLERS.get(strategy, source, "strategy")  # unknown -> lists the valid ones
    soc0 = soc_initial
    if isinstance(soc0, bool) or not isinstance(soc0, (int, float)) or not (0.0 < soc0 < 1.0):
        raise InputError(source, "soc_initial", soc0, "a SoC fraction in (0, 1)")
    par, pp, sim, ctrl_opts = split_sets(dict(sets or {}))
    for k, v in sim.items():
        if k in ("fuel_correction", "plant_codegen") and not isinstance(v, bool):
            raise InputError(source, k, v, SIM_KEYS[k])
        if k == "fuel_correction_offsets" and not (isinstance(v, list) and len(v) >= 2 and
                                                    all(isinstance(q, (int, float)) for q in v)):
            raise InputError(source, k, v, SIM_KEYS[k])
    params = load_params(overrides=par)
    from .plants import finish_run, make_plant, planning_model_kind

    model = build_model(planning_model_kind(plant, cls), params)  # the forward plant is no planning model
    tol = sim.get("max_speed_deficit_kmh", DEFAULT_SPEED_DEFICIT_TOL_KMH)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not 0.0 <= float(tol) < float("inf"):
        raise InputError(source, "max_speed_deficit_kmh", tol, SIM_KEYS["max_speed_deficit_kmh"])
    inputs = external_inputs(model, load_cycle(cycle), speed_deficit_tol_kmh=float(tol))
    p_plant = model_p_vector(model, pp, source, "p")
    en0 = sim.get("engine_on_initial", 0)
    g0 = sim.get("gear_initial", 1)
    if en0 not in (0, 1):
        raise InputError(source, "engine_on_initial", en0, SIM_KEYS["engine_on_initial"])
    if isinstance(g0, bool) or not isinstance(g0, int) or not 1 <= g0 <= params.n_gears:
        raise InputError(source, "gear_initial", g0, f"a gear number 1..{params.n_gears}")
    initial = State(float(soc0), int(en0), int(g0))
    soc_ref = ctrl_opts.get("soc_reference", soc0)

    def opts_for(kind, soc_r=None):
        o = dict(ctrl_opts)
        if cls.tracks_soc_reference:
            o["soc_reference"] = soc_ref if soc_r is None else soc_r
        if pp:
            names = [e[0] for e in (model if kind == model.name else controller_model(kind, params)).signature.p]
            mp = dict(o.get("model_p") or {})
            mp.update({k: v for k, v in pp.items() if k in names})
            o["model_p"] = mp
        return o

    kind = getattr(cls, "model_kind", model.name)
    t0 = time.perf_counter()
    run = Run(params=params, model=model, inputs=inputs, initial=initial, cycle=str(cycle), param_overrides=par)
    ready = cls.prepare(run, opts_for(kind if cls.tracks_soc_reference else model.name), source)
    if ready.controller is None:
        return ready.failure
    controller = ready.controller
    bp = make_plant(plant, ready.model, ready.inputs, p_plant, cycle, codegen=sim.get("plant_codegen", True))
    res = simulate(controller, bp, ready.initial, method=strategy, soc_target=soc_ref,
                   metadata={"build_s": time.perf_counter() - t0, **ready.metadata})
    res = finish_run(bp, res)
    res.summary["wall_s"] = time.perf_counter() - t0
    # eq. 41 is part of every report (the paper's Table 4 compares V_f,corr); it costs a few more
    # runs, so fuel_correction=false skips it.
    if sim.get("fuel_correction", True) and cls.tracks_soc_reference:
        offs = sim.get("fuel_correction_offsets", list(DEFAULT_CORRECTION_OFFSETS))

        def make(sr):
            return cls(params=params, options=opts_for(kind, sr), source=source, model=controller.model)

        res.summary.update(soc_corrected_fuel(make, bp, ready.initial, soc_ref, res, offs))
    return res
