# @package _global_
# The paper's literal recipe: one 125-pattern excitation, per-pattern SGD at eta = 0.1
# (1900 series-parallel + 3357 parallel epochs), per-step SGD for the controller over
# 5329 epochs, one robot from q(0). Expected to fall short where docs/paper.md says.
defaults:
  - override /identification: paper
  - override /controller/optimizer: sgd

dtype: float64             # double precision, as the paper's recipe was measured
excitation:
  n_sequences: 1
predictor:
  context_gain_max: null
  features: pose           # the paper's inputs [VR, VL, x, y, theta]
controller:
  epochs: 5329
  train_robots: 1          # the paper trains one robot, the one that starts at q(0)
  restarts: 1               # one controller, trained from its draw
  lr: 0.1
  mode: per_pattern
  horizon: 1               # the paper's greedy one-step loss (eq. 32)
  smoothness_weight: 0.0
  schedule: constant
  lr_final: 1.0
  keep_best: false
  updates_per_epoch: 1
