description: >-
  Baseline that scales the source cage's bounding box onto the deformed cage's, per axis (the
  cage is still learned; every Gaussian gets the same diagonal Jacobian).
settings:
  deform:
    mode: bbox
