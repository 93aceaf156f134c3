description: >-
  The default settings: exact Jacobian of every Gaussian, NeuralCage losses plus an enclosure term,
  300 network steps and 200 steps of cage refinement.
settings: {}
