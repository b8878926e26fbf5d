"""``phev-ocp bench ecms``: controller step times and full-HDUDDS closed-loop times.

Targets (issue 4): median step <= 2 ms for RB+ECMS, <= 2x that for RB+ECMS-EXT, and <= 5 s for a
full HDUDDS simulation (controller + plant + the Result from the plant's log, after the one-off build).
"""
from __future__ import annotations

import json
import time
from pathlib import Path


from ..registry import BENCH

STRATEGIES = ("rb-ecms", "rb-ecms-gsd", "rb-ecms-ext")


@BENCH.register("ecms")
def bench_ecms(args) -> dict:
    """Median/worst step time per strategy and full-HDUDDS simulation time on EXT-BWD."""
    from ..controllers.ecms import controller_model
    from ..cycles import load_cycle
    from ..models.inputs import external_inputs
    from ..fileio import atomic_write_text
    from ..params import load_params
    from ..plants.backward import BackwardPlant
    from ..plants.base import State
    from ..registry import CONTROLLERS, load_plugins
    from ..closed_loop import simulate

    load_plugins()
    params = load_params()
    model = controller_model("ext-bwd", params)
    cycle = load_cycle("hdudds")
    inputs = external_inputs(model, cycle)
    start = State(soc=0.30, engine_on_prev=0, gear_prev=1)
    rows = {}
    for name in STRATEGIES:
        cls = CONTROLLERS.get(name)
        t0 = time.perf_counter()
        ctrl = cls(params=params, options={"soc_reference": 0.30},
                   model=model if cls.model_kind == model.name else None)
        build_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        res = simulate(ctrl, BackwardPlant(model, inputs), start, method=name)
        sim_s = time.perf_counter() - t1
        m = res.metadata
        rows[name] = {
            "step_ms_median": round(m["step_time_ms_median"], 4),
            "step_ms_worst": round(m["step_time_ms_max"], 4),
            "candidates_per_step": int(ctrl.grid.n_columns),
            "build_s": round(build_s, 3),
            "hdudds_simulation_s": round(sim_s, 3),
            "hdudds_steps": int(inputs.n_steps),
            "fuel_l": round(res.summary["fuel_l"], 4),
            "soc_final": round(res.summary["soc_final"], 4),
        }
    base = rows["rb-ecms"]["step_ms_median"]
    out = {
        "cycle": "hdudds", "plant": "ext-bwd", "strategies": rows,
        "targets": {
            "rb-ecms step <= 2 ms": base <= 2.0,
            "rb-ecms-ext step <= 2x rb-ecms": rows["rb-ecms-ext"]["step_ms_median"] <= 2 * base,
            "full hdudds <= 5 s": all(r["hdudds_simulation_s"] <= 5.0 for r in rows.values()),
        },
        "machine_note": "2 cores; CasADi SX virtual machine, no code generation",
    }
    dest = Path(args.out) if args.out else Path("out/bench")
    dest.mkdir(parents=True, exist_ok=True)
    atomic_write_text(dest / "ecms.json", json.dumps(out, indent=2) + "\n")
    return out
