"""Apply each mutation listed in issue 21 to a copy of the tree and show the test that fails.

    python tests/mutation/listed_mutations.py [NAME ...]      # the issue's mutations (default)
    python tests/mutation/listed_mutations.py --gaps          # the gaps the mutmut run showed

For every mutation: copy ``phev_ocp/``, ``tests/``, ``problems/``, ``cycles/``, ``solvers/`` and
``pyproject.toml`` into a temporary folder, replace one piece of source text there (the original
must occur exactly once), and run the named tests against that copy.  The working tree is never
written.  Exit code 0 when every mutation is caught (its tests fail), 1 otherwise.  Not part of
CI; docs/testing.md lists the output.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COPY = ("phev_ocp", "tests", "problems", "cycles", "solvers", "pyproject.toml")

#: name: (file, original text, mutated text, tests that must fail)
MUTATIONS = {
    "eq41-sign": (
        "phev_ocp/closed_loop.py", "    delta_v_f = -slope\n", "    delta_v_f = slope\n",
        ["tests/test_soc_correction.py"]),
    "n-engine-on-no-initial-start": (
        "phev_ocp/results.py", " + (n > 0 and en_i[0] == 1 and en_prev0 < 0.5))", ")",
        ["tests/test_results.py::test_counts_with_the_previous_mode_known"]),
    "n-engine-on-every-toggle": (
        "phev_ocp/results.py", "np.sum((en_i[1:] == 1) & (en_i[:-1] == 0))", "np.sum(en_i[1:] != en_i[:-1])",
        ["tests/test_results.py::test_counts_with_the_previous_mode_known"]),
    "dp-exact-band-ignored": (
        "phev_ocp/methods/dp/solver.py", "vN = np.where((grid >= lo_n) & (grid <= hi_n), cost_n(grid), np.inf)",
        "vN = cost_n(grid)", ["tests/test_dp.py::test_dp_exact_terminal_with_k_f_equals_brute_force"]),
    "dp-exact-quadratic-zeroed": (
        "phev_ocp/methods/dp/solver.py", "return k_f * (s - sf) ** 2",
        "return 0.0 * (s - sf)",
        ["tests/test_dp.py::test_dp_exact_terminal_with_k_f_equals_brute_force"]),
    "dp-exact-boundary-values-zeroed": (
        "phev_ocp/methods/dp/solver.py",
        "B[N, :, 2], B[N, :, 3] = cost_n(lo_n), cost_n(hi_n)",
        "B[N, :, 2], B[N, :, 3] = 0.0, 0.0",
        ["tests/test_dp.py::test_dp_exact_terminal_with_k_f_equals_brute_force"]),
    "eq30-engine-inertia-sign": (
        "phev_ocp/models/powertrain.py", "* 0.5 * i_e * (omega_mg ** 2 - omega_mg_prev ** 2) / td)",
        "* 0.5 * i_e * (omega_mg_prev ** 2 - omega_mg ** 2) / td)",
        ["tests/test_models.py::test_ext_bwd_transient_power_per_transition_class"]),
    "p-dyn-without-e-e-on": (
        "phev_ocp/models/powertrain.py", "(e_mcl + e_sync_s + e_sync_r + e_mg + e_on) / td",
        "(e_mcl + e_sync_s + e_sync_r + e_mg) / td",
        ["tests/test_models.py::test_ext_bwd_transient_power_per_transition_class"]),
}

#: surviving mutants of the mutmut run (docs/testing.md) that showed a gap, and the test that now
#: catches each: ``python tests/mutation/listed_mutations.py --gaps``
_EDGES = ["tests/test_dp.py::test_value_function_lookup_at_the_grid_and_interval_edges"]
_VALUE = ["tests/test_dp.py::test_value_function_known_answers"]
_BAND = ["tests/test_dp.py::test_dp_exact_terminal_band_defaults_to_one_grid_step"]
_RES, _INP, _ENC = "phev_ocp/results.py", "phev_ocp/models/inputs.py", "phev_ocp/models/encoding.py"
_JSON = ["tests/test_results.py::test_to_json_dict_is_plain_json_with_every_field"]
_CSV = ["tests/test_results.py::test_trajectory_csv_known_text"]
_WRITE = ["tests/test_results.py::test_write_puts_json_csv_and_extra_tables_into_the_folder"]
_PLOTS = ["tests/test_results.py::test_write_with_plots_and_plot_into_a_folder"]
_ARRAYS = ["tests/test_results.py::test_arrays_and_to_pandas_hold_the_trajectory"]
_POINT = ["tests/test_inputs.py::test_point_inputs_known_answers"]
_SYM = ["tests/test_encoding.py::test_symbolic_columns_are_the_numeric_ones"]
_RELAXED = ["tests/test_encoding.py::test_u_relaxed_known_columns"]
_FROM_CONTROLS = ["tests/test_results.py::test_result_from_controls_passes_message_soc_target_and_tolerance"]
_EQ9 = ["tests/test_models.py::test_eq9_electric_shift_map_known_answers"]
_COLUMNS = ["tests/test_results.py::test_every_trajectory_column_is_the_plant_column_in_its_unit"]
_MOD = "phev_ocp/models/modes.py"
_SIG = "phev_ocp/models/signature.py"
_SIGNATURE = ["tests/test_models.py::test_signature_names_units_and_run_time_defaults"]
_ENCODER = ["tests/test_models.py::test_encoder_columns_of_scalars_arrays_and_nothing"]
_HALF = ["tests/test_models.py::test_external_inputs_known_answers_at_half_second_steps"]
_MODES = ["tests/test_models.py::test_mode_screen_and_candidates_known_answers"]
_DELIVERY = ["tests/test_models.py::test_delivery_check_is_the_best_mode_of_the_model_in_chunks"]
_STEP_ERR = ["tests/test_models.py::test_external_inputs_refuse_a_cycle_at_another_step"]
_WALK = ["tests/test_models.py::test_external_inputs_cut_an_undeliverable_acceleration_to_the_largest_deliverable"]
_CELL = "left node.\"\"\"\n    if t < 0.0:\n        t = 0.0\n"
_KER, _DPK = "phev_ocp/methods/dp/kernels.py", "tests/test_dp_kernels.py::"
GAP_MUTATIONS = {
    "cell-first-cell-clamped": ("phev_ocp/methods/dp/kernels.py", _CELL, _CELL.replace("t < 0.0", "t < 1.0"), _EDGES),
    "cell-below-grid-to-node-1": ("phev_ocp/methods/dp/kernels.py", _CELL, _CELL.replace("t = 0.0", "t = 1.0"), _EDGES),
    "cell-last-cell-clamped": ("phev_ocp/methods/dp/kernels.py", "    if t > n - 1:\n", "    if t > n - 2:\n", _EDGES),
    "cell-above-grid-extrapolated": ("phev_ocp/methods/dp/kernels.py", "        t = n - 1.0\n", "        t = n + 1.0\n",
                                     _EDGES),
    "cell-last-node-index": ("phev_ocp/methods/dp/kernels.py", "    if m > n - 2:\n        m = n - 2\n",
                             "    if m > n - 2:\n        m = n - 3\n", _EDGES),
    "lookup-upper-end-rejected": ("phev_ocp/methods/dp/kernels.py", "sn > hi + BOUND_TOL:", "sn > hi - BOUND_TOL:", _EDGES),
    "lookup-cut-cell-as-common": ("phev_ocp/methods/dp/kernels.py", "if vl < np.inf and vr < np.inf:",
                                  "if vl < np.inf and vr <= np.inf:", _EDGES),
    "dv-dsoc-default-engine-on": ("phev_ocp/methods/dp/value.py",
                                  "def dV_dsoc(self, k: int, soc: float, engine_on_prev: float = 0,",
                                  "def dV_dsoc(self, k: int, soc: float, engine_on_prev: float = 1,", _VALUE),
    "dv-dsoc-bottom-end-not-one-sided": ("phev_ocp/methods/dp/value.py", "lo, hi = max(i - 1, 0), min(i + 1, n - 1)",
                                         "lo, hi = max(i - 1, 1), min(i + 1, n - 1)", _VALUE),
    "dv-dsoc-fallback-always-forward": ("phev_ocp/methods/dp/value.py",
                                        "lo, hi = (i, hi) if fin[i] and fin[hi] else (lo, i)",
                                        "lo, hi = (i, hi) if fin[i] or fin[hi] else (lo, i)", _VALUE),
    "dp-bwd-states-as-ext": ("phev_ocp/methods/dp/solver.py", "nd = (model.encoder.n_modes if model.extended else 1) * tab.n_aux",
                             "nd = (model.encoder.n_modes if model.extended else 2) * tab.n_aux",
                             ["tests/test_dp.py::test_dp_exact_terminal_with_k_f_equals_brute_force[bwd-0.00147-1000.0]"]),
    "dp-penalty-terminal-interval-cut": ("phev_ocp/methods/dp/solver.py", "lo_n, hi_n = grid[0], grid[-1]",
                                         "lo_n, hi_n = grid[1], grid[-1]",
                                         ["tests/test_dp.py::test_dp_equals_brute_force_and_error_shrinks[bwd]"]),
    "dp-exact-band-cut-inside-grid": ("phev_ocp/methods/dp/solver.py", "lo_n, hi_n = max(grid[0], sf - band), min(grid[-1], sf + band)",
                                      "lo_n, hi_n = max(grid[1], sf - band), min(grid[-1], sf + band)", _BAND),
    "dp-exact-band-edge-node-excluded": ("phev_ocp/methods/dp/solver.py", "vN = np.where((grid >= lo_n) & (grid <= hi_n)",
                                         "vN = np.where((grid > lo_n) & (grid <= hi_n)", _BAND),
    "eq41-plant-not-passed": ("phev_ocp/closed_loop.py", "simulate(make_controller(soc_reference + d), plant, initial_state,",
                              "simulate(make_controller(soc_reference + d), None, initial_state,",
                              ["tests/test_soc_correction.py"]),
    # the sampled mutmut run's "no tests" mutants: no test of the fast subset reached them
    "result-json-message-key": (_RES, '"message": self.message', '"XXmessageXX": self.message', _JSON),
    "result-write-folder-lost": (_RES, "out = Path(out_dir)\n", "out = Path(None)\n", _WRITE),
    "result-write-csv-path-lost": (_RES, 'atomic_write_text(tmp / "trajectory.csv", trajectory_csv(self.trajectory))',
                                   "atomic_write_text(trajectory_csv(self.trajectory))", _WRITE),
    "result-write-extra-csv-suffix": (_RES, 'not fname.endswith(".csv")', 'not fname.endswith("XX.csvXX")', _WRITE),
    "result-write-extra-csv-name-lost": (_RES, "names.append(atomic_write_text(tmp / fname, text).name)",
                                         "names.append(None)", _WRITE),
    "result-write-plots-of-none": (_RES, "plot_result(self, tmp)", "plot_result(None, tmp)", _PLOTS),
    "result-plot-folder-ignored": (_RES, "return plot_result(self, out_dir)", "return plot_result(self, None)", _PLOTS),
    "result-arrays-none": (_RES, "np.asarray(v) for k, v in self.trajectory.items()",
                           "np.asarray(None) for k, v in self.trajectory.items()", _ARRAYS),
    "result-pandas-extra-columns-lost": (_RES, "sorted(c for c in self.trajectory if c not in TRAJECTORY_COLUMNS)",
                                         "sorted(c for c in self.trajectory if c in TRAJECTORY_COLUMNS)", _ARRAYS),
    "jsonable-list-items-none": (_RES, "[_jsonable(v) for v in obj]", "[_jsonable(None) for v in obj]", _JSON),
    "csv-row-none": (_RES, 'lines.append(",".join(_fmt(a[i]) for a in arrays))', 'lines.append(",".join(None))', _CSV),
    "csv-newline-minus": (_RES, 'return "\\n".join(lines) + "\\n"', 'return "\\n".join(lines) - "\\n"', _CSV),
    "fmt-float-none": (_RES, "xf = float(x)", "xf = float(None)", _CSV),
    "signature-index-group-lost": ("phev_ocp/models/signature.py", "getattr(self, group)", "getattr(group)",
                                   ["tests/test_encoding.py::test_signature_positions_are_the_encoder_rows"]),
    "inputs-window-none": (_INP, "idx = np.minimum(np.arange(start, start + length), self.n_steps - 1)", "idx = None",
                           ["tests/test_inputs.py::test_window_pads_with_the_last_step"]),
    "delivery-call-arg-lost": (_INP, "self.many([tau_w], [omega_w], [omega_w_prev])", "self.many([tau_w], [omega_w_prev])",
                               ["tests/test_inputs.py::test_delivery_check_of_one_step_is_the_batched_one"]),
    "point-inputs-prev-speed-none": (_INP, "speed_prev_kmh = speed_kmh - (accel_mps2 or 0.0) * 3.6 * dt",
                                     "speed_prev_kmh = None", _POINT),
    "point-inputs-accel-none": (_INP, "accel_mps2 = (speed_kmh - speed_prev_kmh) / 3.6 / dt", "accel_mps2 = None", _POINT),
    "point-inputs-grade-times-100": (_INP, "np.arctan(grade_pct / 100.0)", "np.arctan(grade_pct * 100.0)", _POINT),
    "point-inputs-given-torque-replaced": (_INP, "    if tau_w_nm is None:\n", "    if tau_w_nm is not None:\n", _POINT),
    "model-output-index-none": ("phev_ocp/models/powertrain.py", "return self.step.index_out(name)",
                                "return self.step.index_out(None)",
                                ["tests/test_models.py::test_output_index_names_the_step_outputs"]),
    "x-symbolic-gear-lost": (_ENC, "ca.vertcat(soc, engine_on_prev, gear_prev)", "ca.vertcat(soc, engine_on_prev, None)",
                             _SYM),
    "u-symbolic-torque-lost": (_ENC, "ca.vertcat(tau_eR_nm, engine_on, gear, brake_w_nm)",
                               "ca.vertcat(None, engine_on, gear, brake_w_nm)", _SYM),
    "u-relaxed-weights-none": (_ENC, "np.asarray(gear_weights, float)", "np.asarray(None, float)", _RELAXED),
    "u-relaxed-weights-dropped": (_ENC, "np.asarray(gear_weights, float)", "np.asarray(float)", _RELAXED),
    "u-relaxed-scalars-none": (_ENC, "np.broadcast_to(np.asarray(val, float).ravel(), (n,))", "np.broadcast_to(None, (n,))",
                               _RELAXED),
    "x-mode-decodes-nothing": (_ENC, "d = self.decode_x(X)\n", "d = self.decode_x(None)\n",
                               ["tests/test_encoding.py::test_x_mode_is_the_previous_mode"]),
    # survivors of the sampled run in models/ and results.py
    "result-from-controls-message-lost": (
        _RES, "status=status, message=message, metadata=metadata,\n                           summary_extra",
        "status=status, metadata=metadata,\n                           summary_extra", _FROM_CONTROLS),
    "result-from-controls-soc-target-lost": (
        _RES, "summary_extra=summary_extra, soc_target=soc_target, feasibility_tol=feasibility_tol)",
        "summary_extra=summary_extra, feasibility_tol=feasibility_tol)", _FROM_CONTROLS),
    "result-from-controls-tolerance-lost": (
        _RES, "summary_extra=summary_extra, soc_target=soc_target, feasibility_tol=feasibility_tol)",
        "summary_extra=summary_extra, soc_target=soc_target, )", _FROM_CONTROLS),
    "shift-map-speed-grid": (_INP, "ws = np.linspace(0.0, w_max, n_speed)", "ws = np.linspace(w_max, n_speed)", _EQ9),
    "shift-map-gear-weight-2": (_INP, "u[2 + G.ravel(), np.arange(cols)] = 1.0", "u[2 + G.ravel(), np.arange(cols)] = 2.0",
                                _EQ9),
    "shift-map-fallback-flat-argmax": (_INP, "np.argmax(fallback, axis=2)", "np.argmax(fallback, )", _EQ9),
    "shift-map-gear-rows-reversed": (_INP, "u[2 + G.ravel(), np.arange(cols)] = 1.0", "u[2 - G.ravel(), np.arange(cols)] = 1.0",
                                     _EQ9),
    "shift-map-feasible-either-limit": (_INP, "feasible = (tq >= -MARGIN_TOL) & (sp >= -MARGIN_TOL)", "feasible = (tq >= -MARGIN_TOL) | (sp >= -MARGIN_TOL)", _EQ9),
    "shift-map-fallback-at-speed-limit-excluded": (
        _INP, "fallback = np.where(sp >= -MARGIN_TOL, tq, -np.inf)", "fallback = np.where(sp > 0, tq, -np.inf)",
        ["tests/test_models.py::test_eq9_electric_shift_map_top_speed_with_an_exact_final_drive"]),
    "result-from-controls-cycle-lost": (_RES, "return result_from_log(log, method=method, cycle=cycle, status=status,",
                                        "return result_from_log(log, method=method, cycle=None, status=status,",
                                        _FROM_CONTROLS),
    # the sampled mutmut run's survivors in the DP kernels (tests/test_dp_kernels.py)
    "p-index-below-table-to-node-1": (_KER, "        t = 0.0\n        out = 1.0\n",
                                      "        t = 1.0\n        out = 1.0\n",
                                      [_DPK + "test_p_index_clamps_powers_beyond_the_battery_table"]),
    "p-index-above-table-not-flagged": (_KER, "    if t > npn - 1:\n", "    if t > npn + 1:\n",
                                        [_DPK + "test_p_index_clamps_powers_beyond_the_battery_table"]),
    "p-ok-at-above-grid-unclamped": (_KER, "    if i0 > ns - 2:\n", "    if i0 > ns + 2:\n",
                                     [_DPK + "test_p_ok_at_between_nodes_and_at_the_grid_ends"]),
    "control-at-out-of-table-counted-twice": (_KER, "return np.inf, 0, soc\n        npc += 1\n    sn, _ =",
                                              "return np.inf, 0, soc\n        npc += 2\n    sn, _ =",
                                              [_DPK + "test_control_at_known_answers_in_both_modes"]),
    "step-cost-at-pen-none": (_KER, "_control_at(soc, a * nc + c, fuel, pb, pen,",
                              "_control_at(soc, a * nc + c, fuel, pb, None,",
                              [_DPK + "test_step_cost_at_penalty_mode_known_answers"]),
    "step-cost-at-penalty-subtracted": (_KER, "cost = f + kg * npc +", "cost = f - kg * npc +",
                                        [_DPK + "test_step_cost_at_penalty_mode_known_answers"]),
    "step-cost-at-tie-never-to-prefer": (_KER, "and (bc < 0 or gear[bc] != prefer)",
                                         "and (bc < 0 and gear[bc] != prefer)",
                                         [_DPK + "test_step_cost_at_ties_go_to_the_previous_gear"]),
    "backward-step-percol-nc-none": (_KER, "nc = (nextd.size // max(na, 1))", "nc = (nextd.size // max(na, None))",
                                     [_DPK + "test_backward_step_per_column_next_states"]),
    "backward-step-percol-nc-halved": (_KER, "nc = (nextd.size // max(na, 1))", "nc = (nextd.size // max(na, 2))",
                                       [_DPK + "test_backward_step_per_column_next_states"]),
    "backward-step-percol-next-state-index": (_KER, "dn = nextd[a * nc + c] if percol else nextd[c]\n            vrow",
                                              "dn = nextd[a * nc - c] if percol else nextd[c]\n            vrow",
                                              [_DPK + "test_backward_step_per_column_next_states"]),
    "backward-step-grid-top-times": (_KER, "    s1 = s0 + (ns - 1) / inv_hs\n    blk",
                                     "    s1 = s0 + (ns - 1) * inv_hs\n    blk",
                                     [_DPK + "test_backward_step_penalty_mode_known_answers"]),
    "backward-step-penalty-index": (_KER, "base = f + kg * pen[a * nc + c]", "base = f + kg * pen[a * nc - c]",
                                    [_DPK + "test_backward_step_penalty_mode_known_answers"]),
    "backward-step-out-of-table-subtracted": (_KER, "base += kg * pout", "base -= kg * pout",
                                              [_DPK + "test_backward_step_penalty_mode_known_answers"]),
    "backward-step-edge-cell-landing": (_KER,
                                        "sn = r0[i] + w * (r1[i] - r0[i])\n                        cost = base + _lookup_v",
                                        "sn = r0[i] + w / (r1[i] - r0[i])\n                        cost = base + _lookup_v",
                                        [_DPK + "test_backward_step_exclude_mode_interval_cut_inside_a_cell"]),
    "backward-step-penalty-landing": (_KER, "sn = r0[i] + w * (r1[i] - r0[i])\n                if not exclude:",
                                      "sn = r0[i] + w / (r1[i] - r0[i])\n                if not exclude:",
                                      [_DPK + "test_backward_step_penalty_mode_known_answers"]),
    "backward-step-penalty-cost-none": (_KER, "cost = base + extra + _lookup_v(vrow, bnd, sn, s0, inv_hs, ns)",
                                        "cost = None",
                                        [_DPK + "test_backward_step_penalty_mode_known_answers"]),
    "backward-step-interval-next-state-index": (_KER,
                                                "dn = nextd[a * nc + c] if percol else nextd[c]\n            lo = bnext",
                                                "dn = nextd[a * nc - c] if percol else nextd[c]\n            lo = bnext",
                                                [_DPK + "test_backward_step_per_column_next_states"]),
    "backward-step-end-value-gear-none": (_KER, "kg, exclude, nextd, -1, percol)[0]\n            vhi",
                                          "kg, exclude, None, -1, percol)[0]\n            vhi",
                                          [_DPK + "test_backward_step_exclude_mode_interval_cut_inside_a_cell"]),
    "backward-step-end-value-per-control": (_KER, "kg, exclude, nextd, -1, percol)[0]\n            vhi",
                                            "kg, exclude, nextd, percol)[0]\n            vhi",
                                            [_DPK + "test_backward_step_per_column_next_states"]),
    "backward-step-lower-end-value-none": (_KER, "        bout[d, 2] = vlo\n", "        bout[d, 2] = None\n",
                                           [_DPK + "test_backward_step_exclude_mode_interval_cut_inside_a_cell"]),
    "forward-fuel-path-starts-at-1": (_KER, "    fuel_path = 0.0\n", "    fuel_path = 1.0\n",
                                      [_DPK + "test_forward_known_answers"]),
    "forward-missing-state-not-flagged": (_KER, "        a = -1\n", "        a = +1\n",
                                          [_DPK + "test_forward_known_answers"]),
    "step-cost-at-exclude-not-passed": (_KER, "s0, inv_hs, ns, npn, exclude)\n        if f == np.inf:",
                                        "s0, inv_hs, ns, npn, None)\n        if f == np.inf:",
                                        [_DPK + "test_step_cost_at_penalty_mode_known_answers"]),
    "step-cost-at-percol-next-state-index": (_KER, "dn = nextd[a * nc + c] if percol else nextd[c]\n        cost = f",
                                             "dn = nextd[a * nc - c] if percol else nextd[c]\n        cost = f",
                                             [_DPK + "test_forward_known_answers"]),
    "step-cost-at-prefer-at-any-cost": (_KER, "cost < np.inf and gear[c] == prefer",
                                        "cost < np.inf or gear[c] == prefer",
                                        [_DPK + "test_step_cost_at_ties_go_to_the_previous_gear"]),
    "backward-step-penalty-subtracted": (_KER, "base = f + kg * pen[a * nc + c]", "base = f - kg * pen[a * nc + c]",
                                         [_DPK + "test_backward_step_penalty_mode_known_answers"]),
    "backward-step-last-feasible-node-upwards": (_KER, "                ilast -= 1\n", "                ilast += 1\n",
                                                 [_DPK + "test_backward_step_exclude_mode_interval_cut_inside_a_cell"]),
    "backward-step-end-value-not-excluding": (_KER, "kg, exclude, nextd, -1, percol)[0]\n            vhi",
                                              "kg, None, nextd, -1, percol)[0]\n            vhi",
                                              [_DPK + "test_backward_step_exclude_mode_interval_cut_inside_a_cell"]),
    "forward-fuel-of-another-row": (_KER, "fuel_path += fuel[tb + a * nc + bc]", "fuel_path += fuel[tb - a * nc + bc]",
                                    [_DPK + "test_forward_known_answers"]),
    "forward-next-state-per-control": (_KER, "d = nxt[a * nc + bc] if percol else nxt[bc]",
                                       "d = nxt[a * nc + bc] if (percol) and False else nxt[bc]",
                                       [_DPK + "test_forward_known_answers"]),
    "dp-recursion-threads-one": ("phev_ocp/methods/dp/solver.py", "nthr = o.threads or os.cpu_count() or 1",
                                 "nthr = o.threads or os.cpu_count() and 1",
                                 ["tests/test_dp.py::test_dp_reports_the_recursion_threads"]),
    "dp-recursion-threads-key": ("phev_ocp/methods/dp/solver.py", 'meta["recursion_threads"] = nthr',
                                 'meta["XXrecursion_threadsXX"] = nthr',
                                 ["tests/test_dp.py::test_dp_reports_the_recursion_threads"]),
    "dp-value-function-metadata-none": ("phev_ocp/methods/dp/solver.py",
                                        'metadata={"model": model.name, "cycle": problem.inputs.cycle_name}',
                                        "metadata=None", ["tests/test_dp.py::test_dp_reports_the_recursion_threads"]),
    # kernels() (the numba build): mutmut's forked runs find its cache filled, so only a test
    # that empties the cache reaches it
    "kernels-serial-step-none": (_KER, 'g["_backward_step_serial"] = nb.njit(cache=True)(g["_backward_step"])',
                                 'g["_backward_step_serial"] = None', [_DPK + "test_kernels_builds_every_kernel"]),
    "kernels-serial-step-name": (_KER, 'g["_backward_step_serial"] = nb.njit(cache=True)(g["_backward_step"])',
                                 'g["_backward_step_serial"] = nb.njit(cache=True)(g["_BACKWARD_STEP"])',
                                 [_DPK + "test_kernels_builds_every_kernel"]),
    "kernels-parallel-none": (_KER, "nb.njit(parallel=True, cache=True)", "nb.njit(parallel=None, cache=True)",
                              [_DPK + "test_kernels_builds_every_kernel"]),
    "kernels-parallel-step-name": (_KER, 'backward_step=g["_backward_step"]', 'backward_step=g["XX_backward_stepXX"]',
                                   [_DPK + "test_kernels_builds_every_kernel"]),
    "result-unknown-status-message-lost": (_RES, 'raise ValueError(f"status {self.status!r} not in {STATUSES}")',
                                           "raise ValueError(None)",
                                           ["tests/test_results.py::test_a_result_with_an_unknown_status_is_refused_by_name"]),
    "result-engine-on-column-renamed": (_RES, '"engine_on": en,', '"ENGINE_ON": en,', _COLUMNS),
    "result-mg-speed-rpm-times-pi": (_RES, '"mg_speed_rpm": c["omega_mg_radps"] * 30 / np.pi,',
                                     '"mg_speed_rpm": c["omega_mg_radps"] * 30 * np.pi,', _COLUMNS),
    "result-speed-deficit-key-renamed": (_RES, '"speed_deficit_kmh": float(info.speed_deficit_kmh),',
                                         '"SPEED_DEFICIT_KMH": float(info.speed_deficit_kmh),', _COLUMNS),
    "modes-engine-on-speed-or-torque": (_MOD, "self.speed_ok[1, :, k] & (self.engine_max_torque_nm",
                                        "self.speed_ok[1, :, k] | (self.engine_max_torque_nm", _MODES),
    "modes-engine-off-with-engine-bounds": (_MOD, "return np.flatnonzero(self.speed_ok[0, :, k]) + 1",
                                            "return np.flatnonzero(self.speed_ok[1, :, k]) + 1", _MODES),
    "modes-outputs-reshape-none": (_MOD, "else val.reshape(2, G, N))", "else val.reshape(None, G, N))", _MODES),
    "modes-speed-ok-wrong-axis": (_MOD, "speed_ok = np.all(m[rows] >= -MARGIN_TOL, axis=0)",
                                  "speed_ok = np.all(m[rows] >= -MARGIN_TOL, axis=1)", _MODES),
    "modes-outputs-dropped": (_MOD, "outputs=shaped)", "outputs=None)", _MODES),
    "modes-fractions-without-zero-drop-two": (_MOD, "return fr if include_zero else fr[1:]",
                                              "return fr if include_zero else fr[2:]", _MODES),
    "modes-no-mode-two-gears-short": (_MOD, "goff = np.arange(1, screen.n_gears + 1)",
                                      "goff = np.arange(1, screen.n_gears - 1)", _MODES),
    "delivery-chunk-length": (_INP, "m = sl.stop - sl.start", "m = sl.stop + sl.start", _DELIVERY),
    "delivery-margins-without-controls": (_INP, 'model.step(x=x, u=u, v=v, p=p)["margins"][rows]',
                                          'model.step(x=x, v=v, p=p)["margins"][rows]', _DELIVERY),
    "inputs-step-error-source-lost": (_INP, 'raise InputError(cycle.source or cycle.name, "time step", cycle.dt_s,',
                                      'raise InputError("time step", cycle.dt_s,', _STEP_ERR),
    "inputs-step-error-field-lost": (_INP, 'raise InputError(cycle.source or cycle.name, "time step", cycle.dt_s,',
                                     'raise InputError(cycle.source or cycle.name, cycle.dt_s,', _STEP_ERR),
    "inputs-walk-road-speed-lost": (_INP, "t0 = float(road(vm, a, grade[k], 0.0))", "t0 = float(road(a, grade[k], 0.0))",
                                    _WALK),
    "inputs-walk-m-add-none": (_INP, "ma = float(comp.m_add_kg(shift_map.lookup(vm / rw, t0)))", "ma = None", _WALK),
    "inputs-walk-torque-without-m-add": (_INP, "return float(road(vm, a, grade[k], ma)), vm, ma",
                                         "return float(road(vm, a, grade[k], None)), vm, ma", _WALK),
    "inputs-walk-torque-args-shifted": (_INP, "return float(road(vm, a, grade[k], ma)), vm, ma",
                                        "return float(road(a, grade[k], ma)), vm, ma", _WALK),
    "inputs-mean-speed-over-accel": (_INP, "vm0 = speed[:-1] + 0.5 * accel * dt", "vm0 = speed[:-1] + 0.5 / accel * dt",
                                     _HALF),
    "inputs-walk-accel-times-step": (_INP, "a = (speed[k + 1] - achieved[k]) / dt", "a = (speed[k + 1] - achieved[k]) * dt",
                                     _HALF),
    "inputs-walk-check-args-shifted": (_INP, "if not ok(t, vm, v_prev):", "if not ok(vm, v_prev):", _WALK),
    "inputs-walk-skips-a-step": (_INP, "            k += 1\n", "            k += 2\n", _HALF),
    "inputs-demand-lost": (_INP, "m_add_kg=m_add, demand_tau_w_nm=demand, saturated=sat,",
                           "m_add_kg=m_add, demand_tau_w_nm=None, saturated=sat,", _WALK),
    "inputs-time-first-sample-only": (_INP, "time_s=np.asarray(cycle.time_s[:-1], dtype=float), speed_mps=v_mean",
                                      "time_s=np.asarray(cycle.time_s[:+1], dtype=float), speed_mps=v_mean", _HALF),
    "inputs-deficit-at-least-1": (_INP, "speed_deficit_kmh=max(deficit, 0.0), distance_km=float(np.sum(v_mean) * dt / 1000.0),",
                                  "speed_deficit_kmh=max(deficit, 1.0), distance_km=float(np.sum(v_mean) * dt / 1000.0),",
                                  _HALF),
    "inputs-distance-over-step": (_INP, "speed_deficit_kmh=max(deficit, 0.0), distance_km=float(np.sum(v_mean) * dt / 1000.0),",
                                  "speed_deficit_kmh=max(deficit, 0.0), distance_km=float(np.sum(v_mean) / dt / 1000.0),",
                                  _HALF),
    "clamped-curve-not-rounded": ("phev_ocp/models/components.py",
                                  'raw = _interp1(name + "_raw", curve, RPM, kink_width=kink_width)',
                                  'raw = _interp1(name + "_raw", curve, RPM, )',
                                  ["tests/test_models.py::test_rounded_engine_curves_round_their_interior_corners"]),
    "step-function-name": ("phev_ocp/models/powertrain.py", 'step = ca.Function("step_" + kind.replace("-", "_"), [x, u, v, p]',
                           'step = ca.Function("XXstep_XX" + kind.replace("-", "_"), [x, u, v, p]',
                           ["tests/test_models.py::test_step_function_names_name_the_generated_c"]),
    # not reached by the sampled run's time cap; the same tests close them
    "encoder-x-scalar-if-gear-scalar": (_ENC, "np.ndim(engine_on_prev) == 0 and np.ndim(gear_prev) == 0",
                                        "np.ndim(engine_on_prev) == 0 or np.ndim(gear_prev) == 0", _ENCODER),
    "encoder-x-never-scalar": (_ENC, "return X[:, 0] if scalar else X", "return X[:, 0] if (scalar) and False else X",
                               _ENCODER),
    "encoder-gear-check-of-nothing": (_ENC, "if g.size and (g.min() < 1", "if g.size or (g.min() < 1", _ENCODER),
    "signature-scale-default-2": (_SIG, 'p = p + tuple((name, "-", 1.0) for name in TRANSIENT_SCALES)',
                                  'p = p + tuple((name, "-", 2.0) for name in TRANSIENT_SCALES)', _SIGNATURE),
    "signature-gear-unit": (_SIG, 'return tuple((f"gear_{j + 1}", "-") for j in range(n))',
                            'return tuple((f"gear_{j + 1}", "XX-XX") for j in range(n))', _SIGNATURE),
    "signature-gear-prev-names": (_SIG, '(f"gear_prev_{j + 1}", "-") for j in range(n_gears))',
                                  '(f"gear_prev_{j - 1}", "-") for j in range(n_gears))', _SIGNATURE),
    "signature-torque-unit": (_SIG, 'v = (("tau_w_nm", "N m"),', 'v = (("tau_w_nm", "n m"),', _SIGNATURE),
    "eq27-mainshaft-speed-over-range-ratio": ("phev_ocp/models/powertrain.py", "omega_ms = io * omega_w * ca.dot(g, rr)",
                                              "omega_ms = io * omega_w / ca.dot(g, rr)",
                                              ["tests/test_models.py::test_eq27_range_sync_known_answer"]),
    "engine-braking-cut-no-else": ("phev_ocp/models/powertrain.py", "braking_cut = ca.if_else(tau_w < 0, 0.0, 1.0)",
                                   "braking_cut = ca.if_else(tau_w < 0, 0.0, )",
                                   ["tests/test_models.py::test_engine_braking_cut_delivers_no_engine_torque_while_braking"]),
    "table-step-width-over-scale": ("phev_ocp/models/components.py",
                                    "return kink_width * float(np.min(np.diff(np.asarray(nodes, float)))) * scale",
                                    "return kink_width * float(np.min(np.diff(np.asarray(nodes, float)))) / scale",
                                    ["tests/test_models.py::test_rounded_engine_curves_round_their_interior_corners"]),
    "inputs-cycle-name-lost": (_INP, "cycle_name=cycle.name, v=np.vstack([tau, omega, omega_prev]),",
                               "cycle_name=None, v=np.vstack([tau, omega, omega_prev]),", _HALF),
    "inputs-walk-back-on-cycle-wrong-sample": (_INP, "abs(achieved[k - 1] - speed[k - 1]) <= 1e-12",
                                               "abs(achieved[k - 1] - speed[k + 1]) <= 1e-12",
                                               ["tests/test_models.py::test_external_inputs_back_on_a_changing_cycle_after_a_cut"]),
}


def _copy_tree(dest: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc", ".hypothesis")
    for name in COPY:
        src = ROOT / name
        (shutil.copytree(src, dest / name, ignore=ignore) if src.is_dir() else shutil.copy2(src, dest / name))


def run_one(name: str) -> bool:
    path, old, new, tests = {**MUTATIONS, **GAP_MUTATIONS}[name]
    with tempfile.TemporaryDirectory(prefix=f"phev_ocp_mut_{name}_") as tmp:
        work = Path(tmp)
        _copy_tree(work)
        f = work / path
        text = f.read_text()
        if text.count(old) != 1:
            print(f"{name}: the original text occurs {text.count(old)} times in {path}; update MUTATIONS")
            return False
        f.write_text(text.replace(old, new))
        env = {**os.environ, "PYTHONPATH": str(work), "PHEV_OCP_CACHE": str(work / "cache"), "MPLBACKEND": "Agg"}
        where = subprocess.run([sys.executable, "-c", "import phev_ocp; print(phev_ocp.__file__)"], cwd=work,
                               env=env, capture_output=True, text=True).stdout.strip()
        assert where.startswith(str(work)), f"the copy is not what is imported: {where}"
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                              cwd=work, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    failed = [ln.split(" ", 1)[1].split(" - ")[0] for ln in proc.stdout.splitlines() if ln.startswith("FAILED ")]
    caught = proc.returncode == 1 and bool(failed)
    print(f"{name}: {path}: {old.strip()!r} -> {new.strip()!r}")
    print(f"    {'caught by ' + ', '.join(failed) if caught else 'NOT CAUGHT (pytest exit ' + str(proc.returncode) + ')'}"
          f" [{wall:.0f} s]")
    return caught


def main(argv: list[str]) -> int:
    known = {**MUTATIONS, **GAP_MUTATIONS}
    names = list(GAP_MUTATIONS) if argv == ["--gaps"] else (argv or list(MUTATIONS))
    unknown = [n for n in names if n not in known]
    if unknown:
        print("unknown mutation(s): " + ", ".join(unknown) + "; known: " + ", ".join(known))
        return 2
    results = [run_one(n) for n in names]
    print(f"{sum(results)} of {len(results)} mutations caught")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
