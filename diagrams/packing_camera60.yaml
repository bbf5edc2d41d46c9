# As packing_default.yaml, with the camera at the paper's 60 Hz recording rate.
task: packing
camera:
  fps: 60.0
packing:
  base: soft_slanted
