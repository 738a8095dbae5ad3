# Evaluation conditions; every knob off by default (see mobile_nn/scenarios.py for the order).
_target_: mobile_nn.scenarios.Scenario
name: default
periods: 1                  # run length in periods of the trajectory
q0_offset: [0.0, 0.0, 0.0]  # added to the trajectory's start pose (m, m, rad)
noise_std: [0.0, 0.0, 0.0]  # Gaussian pose-measurement noise, std (m, m, rad)
v_max: null                 # wheel-speed saturation |V| <= v_max (m/s)
disturbance:
  kind: none                # none | constant | step | random
  value: [0.0, 0.0]         # m/s added to [VR, VL] (constant, step)
  time: 0.0                 # s, when the step starts
  std: [0.0, 0.0]           # m/s (random)
mismatch:                   # the true plant vs the nominal one, fractions (0.1 = +10%)
  L: 0.0
  right_wheel: 0.0
  left_wheel: 0.0
dynamics:
  kind: none                # none | first_order | pd (mass and inertia behind a velocity loop)
  mass: 9.0                 # kg (the paper's robot)
  inertia: 5.0              # kg m^2
  kp_v: 90.0                # N per m/s   -> time constant mass/kp_v = 0.1 s
  kp_w: 50.0                # N m per rad/s -> inertia/kp_w = 0.1 s
  kd_v: 0.0
  kd_w: 0.0
  substeps: 10
seed: 0
