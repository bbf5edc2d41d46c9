# Pouring 40 g of 1 mm beads from the held cup (100 g) into the cup on the scale, the
# paper's settings and the authors' action steps. Every key is optional: missing ones
# keep the documented defaults of mulsa_drake.config.Scenario (docs/pouring.md).
task: pouring
plant:
  time_step: 0.002
robot:
  grip_force: 20.0
camera:
  enabled: true
  fps: 10.0
pouring:
  initial_mass_g: 100.0   # the paper: 60 or 100
  target_mass_g: 40.0
  step_x: 0.0005          # m per tick
  step_phi_plus: 0.004    # rad per tick, pouring
  step_phi_minus: 0.0012  # rad per tick, back
  test_trial: false       # true: the fixed cup shifted by test_shift_range
  test_shift_range: [0.005, 0.015]
  scale_lag: 0.4          # s, first-order
  scale_resolution: 0.1   # g
  beads:
    repose_deg: 24.0
    beverloo_c: 0.58
    beverloo_k: 1.4
policy_rate_hz: 10.0
