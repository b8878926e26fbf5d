# controller preset written by: phev-ocp calibrate ecms --cycle hdudds --strategy rb-ecms-ext --model ext-bwd
# load with: phev-ocp simulate --strategy rb-ecms-ext --set preset=rb-ecms-ext_hdudds
strategy: rb-ecms-ext
options:
  adaptation: pi
  a_ek_g_per_kwh: 134.042
  k_soc_w: 1595660.0
  w_width: 0.0327629
  p_on_w: 101761.0
  p_off_w: 17631.4
  adapt_ti_s: 288.962
  adapt_k_s: 8.18903
calibration:
  cycle: hdudds
  model: ext-bwd
  objective_l: 2.35485
  fuel_l: 2.38821
  soc_final: 0.307053
  delta_v_f_l_per_soc: -4.72986
  n_evaluations: 61
  initial_objective_l: 2.36725
  optimizer: Nelder-Mead
  message: Maximum number of function evaluations has been exceeded.
