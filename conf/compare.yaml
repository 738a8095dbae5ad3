# scripts/compare.py: every controller on the same scenarios, with the same metrics.
defaults:
  - _self_
  - robot: unicycle

controllers: [neural, neural_adaptive, kanayama, nmpc]   # neural*: trained runs; others: conf/controller/<name>.yaml
scenarios: [paper_lemniscate, circle, rounded_square, lemniscate_mismatch, lemniscate_noise, lemniscate_saturation]
seeds: [0, 1, 2]        # training seeds of the neural controller and noise seeds of the scenarios
runs: []                # optional training run dirs, runs[i] for seeds[i]; seeds without one are trained here
train_overrides: []     # extra overrides for those training runs, e.g. ["controller.horizon=3"]
neural_adaptive: {adapt: true}   # overrides of conf/controller/mlp.yaml for neural_adaptive
tell_classical_v_max: true       # give controllers with a v_max option the scenario's actuator limit
progress: true

# Scenario definitions: a trajectory (name + params) and scenario knobs (conf/scenario/default.yaml).
scenario_defs:
  paper_lemniscate: {trajectory: lemniscate}
  circle: {trajectory: circle}
  rounded_square: {trajectory: rounded_square}
  lemniscate_mismatch: {trajectory: lemniscate, knobs: {periods: 3, mismatch: {L: 0.1, right_wheel: 0.1}}}
  lemniscate_noise: {trajectory: lemniscate, knobs: {noise_std: [0.01, 0.01, 0.02]}}
  lemniscate_saturation: {trajectory: lemniscate, knobs: {v_max: 1.0}}

hydra:
  run:
    dir: outputs/compare/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  job:
    chdir: false
