description: >-
  Baseline that moves Gaussian centres only: rotations, scales and view-dependent colour stay as
  in the source (as position-only cage deformations of point sets do).
settings:
  deform:
    covariance: keep
    rotate_sh: false
