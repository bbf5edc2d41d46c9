# Dense packing on the hard slanted base, the paper's settings (camera at the
# policy rate). Every key is optional: missing ones keep the documented defaults
# of mulsa_drake.config.Scenario. Load with mulsa_drake.config.load_scenario.
task: packing
plant:
  time_step: 0.002
robot:
  grip_force: 20.0
camera:
  enabled: true
  width: 320
  height: 240
  fps: 10.0
packing:
  base: hard_slanted
  step: 0.0005
  time_limit: 40.0
policy_rate_hz: 10.0
