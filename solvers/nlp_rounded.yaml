# Relaxed NLP -> integer recovery -> NLP in tau_eR with fixed integers.  docs/nlp.md
method: nlp-rounded
warm_start: ecms
# integer recovery: the mode sequence minimising the relaxation's costate-priced Hamiltonian
# with the model's exact transition costs
ipopt:
  max_iter: 3000
  tol: 1.0e-6
