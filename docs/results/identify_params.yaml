# P2 parallel plug-in hybrid city bus (Volvo 7900 Electric Hybrid class), the vehicle of
# Soldo, Cvok & Deur, Energies 2022, 15, 8152.
#
# Every scalar is {value, status, ref}.  status is one of
#   paper      - stated in the paper (Appendix A, Table 1, section 3.3)
#   public     - taken from a public source (keys in SOURCES.md)
#   derived    - computed from paper/public values (the ref says how)
#   estimated  - no public source; the reasoning is in SOURCES.md "Estimated"
# Keys carry their unit: _kg, _m, _m2, _kgm2, _rpm, _nm, _s, _w, _v, _a, _ah, _ohm, ...
# Dimensionless keys end in _ratio, _coeff, _eff, _fraction, _count or are named as such.
# Map tables are CSV files in tables/ (copied from shared/params with SOURCES.md).

name: p2_city_bus
gravity_m_per_s2: {value: 9.81, status: public, ref: "standard gravity (rounded)"}
vehicle:
  mass_kg: {value: 12635, status: paper, ref: "P App. A (printed '12.635 kg', read as 12 635 kg)"}
  rolling_resistance_coeff: {value: 0.012, status: paper, ref: "P App. A"}
  final_drive_ratio: {value: 4.72, status: paper, ref: "P App. A"}
  wheel_radius_m: {value: 0.481, status: paper, ref: "P App. A"}
  drag_coeff: {value: 0.7, status: paper, ref: "P App. A"}
  air_density_kg_per_m3: {value: 1.225, status: paper, ref: "P App. A (printed g/m3, read as kg/m3)"}
  frontal_area_m2: {value: 7.52, status: paper, ref: "P App. A"}
gearbox:
  # Table 1 in full: ratio and normalized synchronizer positions s_ps (1,2), s_pm (1,2,3), s_pr (1,2)
  gear_ratios: {value: [14.94, 11.73, 9.04, 7.09, 5.54, 4.35, 3.44, 2.70, 2.08, 1.63, 1.27, 1.00], status: paper, ref: "P Table 1"}
  splitter_positions: {value: [1, 2, 1, 2, 1, 2, 1, 2, 1, 2, 1, 2], status: paper, ref: "P Table 1 s_ps"}
  main_positions: {value: [1, 1, 2, 2, 3, 3, 1, 1, 2, 2, 3, 3], status: paper, ref: "P Table 1 s_pm"}
  range_positions: {value: [1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2], status: paper, ref: "P Table 1 s_pr"}
  # stage ratios implied by Table 1 (h = s * m * r); used for the r-synchronizer slip of eq. 27
  range_ratios: {value: [4.35, 1.00], status: derived, ref: "Table 1: h6/h12 = 4.35 (r1), h12 = 1 (r2)"}
  efficiency_indirect_eff: {value: 0.98, status: public, ref: "G (loss slope 0.0202 of input torque)"}
  efficiency_direct_eff: {value: 0.995, status: public, ref: "G (loss slope 0.0052, gear 12)"}
  spin_loss_torque_nm: {value: 5.8, status: public, ref: "G (T_spin = 5.8 Nm + 0.0059 Nm/rpm * n_in, gearbox input)"}
  spin_loss_torque_per_rpm_nm: {value: 0.0059, status: public, ref: "G"}
final_drive:
  efficiency_eff: {value: 0.98, status: public, ref: "A (loss slope 0.020 of input torque)"}
  drag_torque_nm: {value: 38.0, status: public, ref: "A (no-load drag at axle input; VECTO generic, likely conservative)"}

engine:
  idle_speed_rpm: {value: 600, status: public, ref: "M (VECTO generic idle)"}
  inertia_kgm2: {value: 3.09, status: estimated, ref: "V: 1.3 + 0.41 + 0.27*5.1 L (incl. flywheel and clutch)"}
  fuel_density_kg_per_l: {value: 0.836, status: public, ref: "F"}
  mean_bsfc_g_per_kwh: {value: 195, status: paper, ref: "P App. A, mean A_ek for ECMS"}
  full_load_table: {value: ../../phev_ocp/data/tables/engine_full_load.csv, status: public, ref: "M scaled to 177 kW / 918 Nm (plateau and 2200 rpm rating estimated)"}
  fuel_map_table: {value: ../../phev_ocp/data/tables/engine_fuel_map_grid.csv, status: public, ref: "M scaled to D5K240; cells above full load extrapolated and flagged"}

mg:
  inertia_kgm2: {value: 1.0, status: estimated, ref: "rotor of a 1200 Nm PM machine (range 0.5-1.5)"}
  limits_table: {value: ../../phev_ocp/data/tables/mg_limits.csv, status: public, ref: "E1 150 kW / 1200 Nm"}
  power_map_table: {value: ../../phev_ocp/data/tables/mg_efficiency_map.csv, status: public, ref: "N scaled to 150 kW / 1200 Nm, electric power incl. inverter"}

battery:
  cells_in_series_count: {value: 192, status: derived, ref: "19 kWh / (30 Ah * 3.3 V)"}
  cell_capacity_ah: {value: 30, status: paper, ref: "P App. A Q_max = 30 Ah"}
  interconnect_resistance_ohm: {value: 0.02, status: estimated, ref: "~0.1 mOhm per cell connection * 192"}
  max_discharge_current_a: {value: 300, status: estimated, ref: "10C for 30 Ah"}
  max_charge_current_a: {value: 240, status: estimated, ref: "8C; OppCharge ~150 kW"}
  soc_min_fraction: {value: 0.15, status: public, ref: "S (VECTO generic OVC-HEV window)"}
  soc_max_fraction: {value: 0.85, status: public, ref: "S"}
  aux_power_w: {value: 0.0, status: estimated, ref: "paper models none; ~3 kW is typical (set it to study it)"}
  cell_table: {value: ../../phev_ocp/data/tables/battery_cell.csv, status: public, ref: "B: A123 LFP scaled to 30 Ah; r_ohm = 10-s resistance"}

inertias:
  clutch_disc_kgm2: {value: 0.10, status: estimated, ref: "SOURCES Estimated"}
  input_shaft_kgm2: {value: 0.05, status: estimated, ref: "at input speed"}
  countershaft_kgm2: {value: 0.08, status: estimated, ref: "at countershaft speed"}
  mainshaft_kgm2: {value: 0.10, status: estimated, ref: "at mainshaft speed"}
  output_shaft_kgm2: {value: 0.20, status: estimated, ref: "at gearbox output speed (incl. range planetary)"}
  propshaft_kgm2: {value: 0.05, status: estimated, ref: "at gearbox output speed"}
  final_drive_kgm2: {value: 2.0, status: estimated, ref: "at wheel speed (differential, half-shafts)"}
  wheels_total_kgm2: {value: 77.0, status: estimated, ref: "6 wheels * 11.9 (W) + hubs/brakes"}

transient:
  # Section 3.3 low-level control timings
  clutch_engagement_time_s: {value: 0.27, status: paper, ref: "P eq. 14, Delta t_mcl"}
  clutch_actuator_lag_s: {value: 0.050, status: paper, ref: "P sec. 2.3, T_mcl"}
  synchronizer_lag_s: {value: 0.020, status: paper, ref: "P sec. 2.3"}
  engine_torque_ramp_s: {value: 0.10, status: paper, ref: "P sec. 3.3.2 phase 2"}
  time_to_idle_s: {value: 0.3066, status: derived, ref: "phev-ocp identify: mean of 280 FWD experiments (std 0.0844, range 0.16..0.46); 436 experiments, identify_experiments.csv"}
  # r_c (eq. 16) for the five transient modes of Appendix C.  No FWD identification yet:
  # dead-time fractions of the 1 s step from the sec. 3.3 timings (docs/models.md, "r_c defaults").
  rc_engine_on_fraction: {value: 0.3753, status: derived, ref: "phev-ocp identify: mean of 66 FWD experiments (std 0.0735, range 0.301..0.721); 436 experiments, identify_experiments.csv"}
  rc_engine_on_shift_m_fraction: {value: 0.5557, status: derived, ref: "phev-ocp identify: mean of 148 FWD experiments (std 0.0684, range 0.435..0.823); 436 experiments, identify_experiments.csv"}
  rc_engine_on_shift_no_m_fraction: {value: 0.4944, status: derived, ref: "phev-ocp identify: mean of 66 FWD experiments (std 0.0688, range 0.377..0.633); 436 experiments, identify_experiments.csv"}
  rc_shift_m_fraction: {value: 0.7055, status: derived, ref: "phev-ocp identify: mean of 102 FWD experiments (std 0.102, range 0.56..0.99); 436 experiments, identify_experiments.csv"}
  rc_shift_no_m_fraction: {value: 0.6546, status: derived, ref: "phev-ocp identify: mean of 54 FWD experiments (std 0.0867, range 0.54..0.935); 436 experiments, identify_experiments.csv"}
  # the fractions above are of this step; a model discretised with another T_d keeps the dead
  # times (seconds) and rescales them: r_c(T_d) = min(1, r_c * rc_reference_step_s / T_d)
  rc_reference_step_s: {value: 1.0, status: paper, ref: "P sec. 2.2, T_d = 1 s (the step the r_c fractions refer to)"}
  include_m_add_flag: {value: 1, status: paper, ref: "P eq. 30 (1 = add the rotating-mass term to tau_w for EXT-BWD)"}
  # two terms for what the forward plant does and EXT-BWD did not count (docs/models.md, "Terms from
  # the FWD validation"); 0 leaves EXT-BWD as the paper wrote it
  engine_braking_cut_flag: {value: 0, status: derived, ref: "P sec. 3.3.1: the LLC resets tau_eR to 0 while the driver brakes (1 = EXT-BWD delivers no engine torque when tau_w < 0)"}
  engine_kinetic_energy_flag: {value: 0, status: derived, ref: "1 = charge the engine's kinetic energy at a start (from idle, above eq. 29) and its change at a shift with the engine on; FWD loses it when the engine stops"}

control:
  p_on_w: {value: 80000, status: paper, ref: "P App. A"}
  p_off_w: {value: 30000, status: paper, ref: "P App. A"}
  k_soc_w: {value: 736000, status: paper, ref: "P App. A"}
  delta_soc_fraction: {value: 0.02, status: paper, ref: "P App. A"}
forward:
  # Forward-looking dynamic model (P sec. 2.3) and its low-level control (P sec. 3.3); docs/forward.md.
  # The clutch and synchronizer actuator lags and the 0.27 s / 0.1 s timings are in transient: above.
  llc_sample_time_s: {value: 0.020, status: paper, ref: "P sec. 3.3 (low-level control sampled at 20 ms)"}
  mg_torque_lag_s: {value: 0.010, status: paper, ref: "P sec. 2.3 T_MG"}
  engine_torque_fall_lag_s: {value: 0.010, status: paper, ref: "P sec. 2.3 (torque decrease); rise: engine turbo PT1 table"}
  engine_boost_free_torque_fraction: {value: 0.45, status: estimated, ref: "SOURCES Estimated 'boost-free torque fraction' (shared params engine.turbo_naturally_aspirated_torque_fraction): available at once; above it the turbo PT1 builds the full-load torque up (VECTO transient full load)"}
  brake_lag_s: {value: 0.010, status: paper, ref: "P sec. 2.3"}
  clutch_capacity_nm: {value: 2000, status: estimated, ref: "tau_mcl,max: ~2.2x the 918 Nm engine peak (HD single-plate clutch)"}
  splitter_sync_capacity_nm: {value: 400, status: estimated, ref: "cone torque at the input shaft; ~0.15 s to synchronize I_MG1 over a splitter step at 1500 rpm"}
  main_sync_capacity_nm: {value: 150, status: estimated, ref: "P sec. 2.3 replaces the m dog clutches by (half-)synchronizers; small cone, the M/G synchronizes"}
  range_sync_capacity_nm: {value: 800, status: estimated, ref: "range synchronizer cone torque at the mainshaft"}
  engaged_capacity_nm: {value: 50000, status: estimated, ref: "engaged dog teeth: never slip in the operating range"}
  stiction_margin_fraction: {value: 0.05, status: estimated, ref: "static over kinetic capacity (unlock hysteresis)"}
  splitter_ratios: {value: [1.27, 1.00], status: derived, ref: "Table 1: h11/h12 = 1.27 (s1), s2 = 1 by choice of the countershaft reference speed"}
  shaft_stiffness_nm_per_rad: {value: 90000, status: estimated, ref: "SOURCES Estimated: output-shaft compliance at the wheel side"}
  shaft_damping_nms_per_rad: {value: 1000, status: estimated, ref: "SOURCES Estimated: damping ratio 0.05-0.2 over the gears"}
  tyre_friction_coeff: {value: 0.8, status: estimated, ref: "Pacejka D/F_z, dry asphalt"}
  tyre_shape_coeff: {value: 1.65, status: estimated, ref: "Pacejka C, longitudinal (typical value)"}
  tyre_slip_stiffness_coeff: {value: 10.0, status: estimated, ref: "Pacejka BCD/F_z: longitudinal slip stiffness per unit load, truck tyre"}
  tyre_relaxation_length_m: {value: 0.5, status: estimated, ref: "longitudinal relaxation length of a 22.5 in truck tyre"}
  fuel_lhv_j_per_kg: {value: 42.7e6, status: public, ref: "F (diesel LHV 42,700 kJ/kg)"}
  engine_zero_speed_band_radps: {value: 1.0, status: estimated, ref: "drag torque regularised to 0 at standstill over this band"}
  wheel_zero_speed_band_radps: {value: 0.2, status: estimated, ref: "transmission spin loss regularised to 0 at standstill"}
  vehicle_zero_speed_band_mps: {value: 0.05, status: estimated, ref: "rolling resistance regularised to 0 at standstill"}
  engine_fire_speed_fraction: {value: 0.9, status: estimated, ref: "the engine fires once dragged above this fraction of idle speed"}
  engine_stall_speed_fraction: {value: 0.5, status: estimated, ref: "below this fraction of idle the ECU cuts the fuel (stall); the firing engine's lower speed bound"}
  idle_governor_gain_nms_per_rad: {value: 20.0, status: estimated, ref: "P idle governor while the clutch is open"}
  clutch_lock_slip_radps: {value: 2.0, status: estimated, ref: "P sec. 3.3.2 phase 2 'zero-speed threshold'"}
  clutch_close_ramp_s: {value: 0.10, status: estimated, ref: "P sec. 3.3.2 phase 3 ramp of c_mclR to 1 (duration not given)"}
  mg_sync_slip_radps: {value: 3.0, status: estimated, ref: "P sec. 3.3.3 phase 4 starts when omega_m2 'approaches' omega_ms"}
  mg_sync_damping_ratio: {value: 0.707, status: estimated, ref: "damping optimum D2 = 0.5 (P gives none for the M/G speed PI)"}
  mg_sync_equivalent_time_constant_s: {value: 0.06, status: estimated, ref: "3x the 20 ms sampling (P gives none)"}
  shift_torque_ramp_s: {value: 0.10, status: estimated, ref: "P sec. 3.3.3 phase 5 M/G torque build-up (duration not given)"}
  regen_fade_speed_mps: {value: 1.0, status: estimated, ref: "below this speed the generator limit of eq. 13 fades to 0 (regeneration cannot hold a bus at rest)"}
  bms_soc_derate_band_fraction: {value: 0.005, status: estimated, ref: "the BMS ramps the discharge (charge) current limit to 0 over this SoC band above soc_min (below soc_max)"}
  driver_damping_ratio: {value: 0.45, status: paper, ref: "P sec. 3.1"}
  driver_equivalent_time_constant_s: {value: 0.75, status: paper, ref: "P sec. 3.1"}
