"""``phev-ocp calibrate ecms``: search an RB+ECMS controller's parameters on a cycle, write a preset.

The search is :func:`phev_ocp.controllers.calibration.calibrate`; the preset goes to
``controllers/<strategy>_<cycle>.yaml`` (or ``--name``), and ``phev-ocp simulate --set
preset=NAME`` runs it (:mod:`phev_ocp.controllers.presets`).
"""
from __future__ import annotations

from ..registry import COMMANDS


class CalibrateCommand:
    help = "search a controller's parameters on a cycle (scipy.optimize) and write a controller preset"

    def add_arguments(self, parser) -> None:
        parser.add_argument("target", choices=["ecms"], help="what to calibrate: ecms (the RB+ECMS family)")
        parser.add_argument("--cycle", default="hdudds",
                            help="built-in cycle name or CSV path, or several separated by commas (the objective "
                                 "is then the mean of the cycles' relative objectives; default hdudds)")
        parser.add_argument("--holdout", default="",
                            help="cycles (comma-separated) the search does not see; the calibrated controller is "
                                 "run on them once and reported (cross-validation)")
        parser.add_argument("--strategy", default="rb-ecms-ext", help="rb-ecms, rb-ecms-gsd or rb-ecms-ext")
        parser.add_argument("--model", default="ext-bwd", help="the backward plant: bwd or ext-bwd")
        parser.add_argument("--parameters", default=None,
                            help="comma-separated options to search (default: a_ek_g_per_kwh, k_soc_w, w_width, "
                                 "p_on_w, p_off_w, adapt_ti_s, adapt_k_s)")
        parser.add_argument("--adaptation", default="pi", choices=["pi", "none"],
                            help="the SoC adaptation of the calibrated controller (default pi)")
        parser.add_argument("--reference", default="fuel", choices=["fuel", "dp"],
                            help="the objective: fuel (eq. 41-corrected fuel with the start's slope, default) or "
                                 "dp (excess over the DP optimum at each run's own SoC(t_f), a DP sweep of SoC_f "
                                 "per cycle solved once)")
        parser.add_argument("--reference-preset", default="dp_paper",
                            help="DP solver preset of --reference dp (default dp_paper)")
        parser.add_argument("--aggregate", default="mean", choices=["mean", "max"],
                            help="with --reference dp and several cycles: mean (default) or max of the cycles' "
                                 "objectives")
        parser.add_argument("--max-evaluations", type=int, default=80, help="closed-loop runs of the search")
        parser.add_argument("--soc-initial", type=float, default=0.30, help="initial SoC and SoC_R")
        parser.add_argument("--soc-band", type=float, default=0.01, help="charge-sustaining band of SoC(t_f)")
        parser.add_argument("--name", default=None, help="preset name (default <strategy>_<cycle>)")
        parser.add_argument("--start", default=None,
                            help="start from this preset's options instead of the defaults (a refinement)")
        parser.add_argument("--out-dir", default=None, help="folder of the preset (default controllers/)")

    def run(self, args) -> int:
        import json
        import sys
        from pathlib import Path

        import yaml

        from ..controllers.calibration import DEFAULT_PARAMETERS, calibrate
        from ..controllers.presets import presets_dir
        from ..errors import InputError
        from ..fileio import atomic_write_text
        from ..progress import note

        if args.max_evaluations < 2:
            raise InputError("--max-evaluations", "--max-evaluations", args.max_evaluations, "a whole number >= 2")
        if not 0.0 < args.soc_initial < 1.0:
            raise InputError("--soc-initial", "--soc-initial", args.soc_initial, "a SoC fraction in (0, 1)")
        if not 0.0 < args.soc_band < 0.5:
            raise InputError("--soc-band", "--soc-band", args.soc_band, "a SoC band in (0, 0.5)")
        if args.model not in ("bwd", "ext-bwd"):
            raise InputError("--model", "--model", args.model, "bwd or ext-bwd")
        names = DEFAULT_PARAMETERS if args.parameters is None else [s.strip() for s in args.parameters.split(",") if s.strip()]
        if args.adaptation == "none":
            names = [n for n in names if not n.startswith("adapt_")]

        def show(i, rec):
            per = ", ".join(f"{c}: V_f {r['fuel_l']:.4f} L, SoC(t_f) {r['soc_final']:.4f} ({r['status']})"
                            + (f", {r['excess_pct']:+.2f} % over DP" if "excess_pct" in r else "")
                            for c, r in rec["cycles"].items())
            note(f"calibrate: run {i}: J = {rec['objective']:.4f}; {per}")

        base = {"adaptation": args.adaptation}
        if args.start is not None:
            from ..controllers.presets import load_preset

            base = {**load_preset(args.start, args.strategy, "--start"), **base}
        cal = calibrate(args.strategy, args.cycle, args.model, parameters=names,
                        base_options=base, soc_initial=args.soc_initial,
                        soc_band=args.soc_band, max_evaluations=args.max_evaluations, callback=show,
                        holdout=[c.strip() for c in args.holdout.split(",") if c.strip()],
                        reference=args.reference, reference_preset=args.reference_preset, aggregate=args.aggregate)
        missing = [c for c, pts in cal.dp_points.items() if not pts] if args.reference == "dp" else []
        if missing:  # every run scored as failed: no preset from that
            print(f"phev-ocp: calibrate: the DP reference ({args.reference_preset}) found no solution on "
                  f"{', '.join(missing)}; no preset written", file=sys.stderr)
            return 1
        cycle_tag = "_".join(Path(c.strip()).stem for c in str(args.cycle).split(",") if c.strip())
        name = args.name or f"{args.strategy}_{cycle_tag}"
        dest = Path(args.out_dir) if args.out_dir else presets_dir()
        dest.mkdir(parents=True, exist_ok=True)
        ref = (f" --reference dp --reference-preset {args.reference_preset} --aggregate {args.aggregate}"
               if args.reference == "dp" else "")
        hold = f" --holdout {args.holdout}" if args.holdout else ""
        ref += f" --parameters {','.join(names)} --adaptation {args.adaptation}" + (
            f" --start {args.start}" if args.start else "")
        header = (f"# controller preset written by: phev-ocp calibrate ecms --cycle {args.cycle}{hold} --strategy "
                  f"{args.strategy} --model {args.model}{ref}\n# load with: phev-ocp simulate --strategy {args.strategy} "
                  f"--set preset={name}\n")
        path = atomic_write_text(dest / f"{name}.yaml", header + yaml.safe_dump(_plain(cal.preset()), sort_keys=False))
        print(json.dumps({"preset": str(path), "options": _plain(cal.options), "objective_l": cal.objective,
                          "initial_objective_l": cal.initial_objective, "best": cal.best, "initial": cal.initial,
                          "held_out": _plain(cal.holdout),
                          "n_evaluations": cal.n_evaluations, "wall_s": round(cal.wall_s, 1)}, indent=2))
        return 0


def _plain(obj):
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "item"):
        return obj.item()
    if isinstance(obj, float):
        return float(f"{obj:.6g}")
    return obj


COMMANDS.register("calibrate")(CalibrateCommand())
