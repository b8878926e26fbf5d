# Relaxed NLP -> integer recovery -> NLP in tau_eR with fixed integers.  docs/nlp.md
method: nlp-rounded
warm_start: ecms
# costate: the mode sequence minimising the relaxation's costate-priced Hamiltonian with the
# model's exact transition costs; ratio / sur: rounding of the relaxed weights (dwell below)
gear_rounding: costate
min_dwell_steps: 3          # ratio / sur only
engine_min_dwell_steps: 3   # ratio / sur only
ipopt:
  max_iter: 3000
  tol: 1.0e-6
