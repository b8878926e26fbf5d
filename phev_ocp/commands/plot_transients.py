"""``phev-ocp plot-transients``: the forward plant's low-level control in three transients, like the
paper's Figs 10-12: an engine start, an engine-on 8->9 upshift, an engine-off 12->10 downshift
while braking.  Each scenario is a short synthetic cycle with scripted 1 Hz actions
(open loop); the figures and the 20 ms traces go to ``--out``.
"""
from __future__ import annotations

from ..registry import COMMANDS

#: scenario -> (speed profile (t_s, km/h) knots, duration s, actions per step (engine_on, gear, tau_eR), window)
SCENARIOS = {
    "engine_on": {"knots": [(0, 30), (12, 30)], "gear_prev": 9, "engine_prev": 0,
                  "actions": lambda k: (int(k >= 4), 9, 300.0 if k >= 4 else 0.0), "window": (3.8, 5.6),
                  "title": "engine-on (Fig. 10)"},
    "upshift_8_9": {"knots": [(0, 28), (6, 31), (12, 33)], "gear_prev": 8, "engine_prev": 1,
                    "actions": lambda k: (1, 8 if k < 6 else 9, 250.0), "window": (5.8, 8.0),
                    "title": "engine-on 8-9 upshift (Fig. 11)"},
    # as in the paper's Fig. 12: before the shift the M/G regenerates all of the braking demand;
    # the shift (from 6 s) coincides with a harder deceleration, so after it the M/G saturates
    # and the brakes take the rest (eq. 13)
    "downshift_12_10_braking": {"knots": [(0, 60), (4, 57), (6.2, 51), (12, 28)], "gear_prev": 12,
                                "engine_prev": 0, "actions": lambda k: (0, 12 if k < 6 else 10, 0.0),
                                "window": (5.6, 7.6), "title": "engine-off 12-10 downshift with braking (Fig. 12)"},
}


def run_scenario(name: str, params=None, codegen: bool = True):
    """Run one scenario; returns ``(Result, trace)``."""
    import numpy as np

    from ..closed_loop import simulate
    from ..cycles import Cycle
    from ..models import build_model
    from ..models.inputs import external_inputs
    from ..params import load_params
    from ..plants import finish_run, make_plant
    from ..plants.base import State
    from ..plants.forward_replay import StoredControls

    sc = SCENARIOS[name]
    params = params or load_params()
    knots = np.asarray(sc["knots"], float)
    t = np.arange(0.0, knots[-1, 0] + 1.0)
    v = np.interp(t, knots[:, 0], knots[:, 1]) / 3.6
    cycle = Cycle(name=name, time_s=t, speed_mps=v, grade_rad=np.zeros_like(t), source=f"scenario:{name}")
    model = build_model("bwd", params)
    inputs = external_inputs(model, cycle)
    n = inputs.n_steps
    acts = [sc["actions"](k) for k in range(n)]
    controls = {"engine_on": np.array([a[0] for a in acts], float), "gear": np.array([a[1] for a in acts], float),
                "engine_torque_ref_nm": np.array([a[2] for a in acts], float)}
    plant = make_plant("fwd", model, inputs, model.default_p(), cycle, codegen=codegen)
    res = simulate(StoredControls(controls, model.dt_s, f"scenario:{name}"), plant,
                   State(0.5, sc["engine_prev"], sc["gear_prev"]), method="scenario", desc=f"scenario {name}")
    res = finish_run(plant, res)
    return res, plant.trace()


def plot_scenario(name: str, trace: dict, path) -> None:
    """Five panels of one scenario's 20 ms trace over its window: phases and clutch, speeds,
    synchronizer positions, machine torques, wheel torques (demand and brakes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from ..fileio import atomic_write

    sc = SCENARIOS[name]
    t = trace["time_s"]
    sel = (t >= sc["window"][0]) & (t <= sc["window"][1])
    T = t[sel]

    def c(k):
        return trace[k][sel]

    fig, ax = plt.subplots(5, 1, figsize=(8, 12), sharex=True)
    ax[0].plot(T, c("gear"), label="gear")
    ax[0].plot(T, c("phase"), label="phase (1-3 engine-on, 11-15 shift)")
    ax[0].plot(T, 10 * c("c_mclR"), "--", label="10 c_mclR")
    ax[0].plot(T, 10 * c("c_mcl"), label="10 c_mcl")
    ax[1].plot(T, c("omega_e_radps"), label="omega_e")
    ax[1].plot(T, c("omega_mg_radps"), label="omega_MG")
    ax[1].plot(T, c("omega_m_target_radps"), "--", label="omega_MG target (new gear)")
    ax[1].plot(T, c("slip_mcl_radps"), label="clutch slip")
    ax[1].set_ylabel("rad/s")
    ax[2].plot(T, c("s_psR"), "--", label="s_psR")
    ax[2].plot(T, c("s_ps"), label="s_ps")
    ax[2].plot(T, c("s_pmR"), "--", label="s_pmR")
    ax[2].plot(T, c("s_pm"), label="s_pm")
    ax[3].plot(T, c("tau_eR_nm"), "--", label="tau_eR*")
    ax[3].plot(T, c("tau_e_nm"), label="tau_e")
    ax[3].plot(T, c("tau_mgR_nm"), "--", label="tau_MGR")
    ax[3].plot(T, c("tau_mg_nm"), label="tau_MG")
    ax[3].plot(T, c("tau_mg_min_nm"), ":", label="tau_MG,min")
    ax[3].set_ylabel("N m")
    # the wheel torques, like Fig. 12b: the driver's demand and the brake reference and response
    ax[4].plot(T, c("tau_wd_nm"), label="tau_wd (driver demand at the wheels)")
    ax[4].plot(T, -c("tau_brkR_nm"), "--", label="-tau_brkR")
    ax[4].plot(T, -c("tau_brk_nm"), label="-tau_brk")
    ax[4].set_ylabel("N m at the wheels")
    ax[4].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7, loc="best")
    ax[0].set_title(sc["title"])
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    plt.close(fig)
    del np


class PlotTransientsCommand:
    help = "the forward plant in an engine start, an 8-9 upshift and a braking 12-10 downshift (Figs 10-12)"

    def add_arguments(self, parser) -> None:
        parser.add_argument("--out", default="out/transients", help="output folder (PNG and trace CSV per scenario)")
        parser.add_argument("--scenario", action="append", choices=sorted(SCENARIOS),
                            help="only these scenarios (default: all three)")

    def run(self, args) -> int:
        from pathlib import Path

        from ..fileio import atomic_write_text, check_output_dir
        from ..plants.forward import trace_csv

        out = Path(check_output_dir(args.out))
        out.mkdir(parents=True, exist_ok=True)
        ok = True
        for name in args.scenario or list(SCENARIOS):
            res, trace = run_scenario(name)
            atomic_write_text(out / f"{name}_trace.csv", trace_csv(trace))
            plot_scenario(name, trace, out / f"{name}.png")
            print(f"{name}: {res.status} {res.message} -> {out / (name + '.png')}")
            ok = ok and res.status != "failed"
        return 0 if ok else 1


COMMANDS.register("plot-transients")(PlotTransientsCommand())
