description: >-
  The CAGE-GS paper's settings, for side-by-side comparisons: the Jacobian by autograd at 10,000
  sampled Gaussians (nearest sample's Jacobian elsewhere), NeuralCage's losses and learning-rate
  schedule only (no enclosure term), no refinement stage.
settings:
  deform:
    jacobian: sampled
    jacobian_samples: 10000
    jacobian_batch: 200
  learn:
    enclosure_weight: 0.0
    refine_steps: 0
    lr_decay_at: [0.4, 0.8]
