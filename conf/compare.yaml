# scripts/compare.py: every controller on the same scenarios, with the same metrics.
defaults:
  - _self_
  - robot: unicycle

controllers: [neural, neural_adaptive, kanayama, nmpc]   # neural*: trained runs; others: conf/controller/<name>.yaml
scenarios: [paper_lemniscate, circle, rounded_square, figure8, lemniscate_offset_position, lemniscate_offset_heading,
            lemniscate_mismatch, lemniscate_noise, lemniscate_saturation, lemniscate_dynamics]
seeds: [0, 1, 2]        # training seeds of the neural controller and noise seeds of the scenarios
runs: []                # optional training run dirs, runs[i] for seeds[i]; seeds without one are trained here
train_overrides: []     # extra overrides for those training runs, e.g. ["controller.horizon=3"]
neural_adaptive: {adapt: true}   # overrides of conf/controller/mlp.yaml for neural_adaptive
tell_classical_v_max: true       # give controllers with a v_max option the scenario's actuator limit
progress: true

# Scenario definitions: a trajectory (name + params), scenario knobs (conf/scenario/default.yaml)
# and, optionally, neural_adaptive: overrides of the adapting controller there, and
# train_overrides: the neural runs for that scenario are trained with them
# (every controller then knows the same actuator bound: NMPC as a constraint, Kanayama
# clipped, the neural controller through its output bound).
scenario_defs:
  paper_lemniscate: {trajectory: lemniscate}
  circle: {trajectory: circle}
  rounded_square: {trajectory: rounded_square}
  figure8: {trajectory: figure8}
  # starts off the reference; two periods, so the final one shows where each settles
  lemniscate_offset_position: {trajectory: lemniscate, knobs: {periods: 2, q0_offset: [0.2, -0.2, 0.0]}}
  lemniscate_offset_heading: {trajectory: lemniscate, knobs: {periods: 2, q0_offset: [0.0, 0.0, 0.7]}}
  lemniscate_mismatch: {trajectory: lemniscate, knobs: {periods: 3, mismatch: {L: 0.1, right_wheel: 0.1}}}
  lemniscate_noise: {trajectory: lemniscate, knobs: {noise_std: [0.01, 0.01, 0.02]}}
  lemniscate_saturation: {trajectory: lemniscate, knobs: {v_max: 1.0}, train_overrides: [controller.v_max=1.0]}
  # the adapting controller is told the plant's one-sample input delay (the velocity loop),
  # as the classical ones are told an actuator bound; its rate, 0.01, tracked best of
  # 1e-3..2e-2 on seeds 0-2 (docs/baselines.md)
  lemniscate_dynamics: {trajectory: lemniscate, knobs: {periods: 3, dynamics: {kind: first_order}},
                        neural_adaptive: {adapt_delay: 1, adapt_lr: 0.01}}

hydra:
  run:
    dir: outputs/compare/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  job:
    chdir: false
