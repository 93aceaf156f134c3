description: >-
  A fast preview: fewer samples and learning steps, no refinement stage. Good for checking frames
  and the selection before a full run.
settings:
  selection:
    num_samples: 10000
  learn:
    num_steps: 100
    refine_steps: 0
    eval_samples: 2000
