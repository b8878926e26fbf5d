# Battery size x cycle x model, charge-sustaining DP on the coarse grid (18 runs).
#   phev-ocp sweep problems/sweeps/battery_cycle_model.yaml --out out/sweep_battery
# Each axis is a list; the runs are every combination.  Keys: problem keys (cycle, model,
# soc_final, solver ...), preset options (solver.soc_levels ...) and vehicle parameters
# (vehicle.GROUP.KEY, the keys of phev_ocp/data/bus_p2_citybus.yaml).  docs/sweeps.md
name: battery_cycle_model
problem: hdudds_ext_bwd            # the base problem (problems/hdudds_ext_bwd.yaml): SoC 0.30 -> 0.30
set:
  solver: dp_fast
axes:
  vehicle.battery.cells_in_series_count: [160, 192, 224]   # 192 is the bus (19 kWh)
  cycle: [hdudds, manhattan, orange_county]
  model: [bwd, ext-bwd]
