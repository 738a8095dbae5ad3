# Offline identification: series-parallel, then parallel (eq. 14).
restarts: 4               # initial predictors tried per run; the best after restart_epochs is trained on
restart_epochs: 10
series_parallel:
  epochs: 30               # each epoch: record the context states, then updates_per_epoch steps on all patterns
  lr: 1.0
  optimizer:               # Levenberg-Marquardt: one damped Gauss-Newton solve per step, per member
    _target_: mobile_nn.lm.LevenbergMarquardt
    _partial_: true
    damping: 0.01
  mode: batched            # batched | per_pattern (the paper's rule; needs a first-order optimiser)
  gradient: truncated      # truncated (eq. 15-26: recorded states as inputs) | full (through the recurrence)
  error_units: network      # network: x, y, theta in units of their largest one-step increment | physical: m, rad
  schedule: constant
  lr_final: 1.0
  keep_best: true
  patience: null           # epochs without a better MSE before the stage ends (null: all epochs)
  updates_per_epoch: 5     # optimiser steps per epoch
parallel:
  epochs: 100
  lr: 0.0005
  optimizer:
    _target_: torch.optim.Adam
    _partial_: true
  mode: batched
  gradient: truncated
  error_units: network
  schedule: constant
  lr_final: 1.0
  keep_best: true
  patience: 10             # its truncated steps seldom lower the free run (docs/paper.md)
  updates_per_epoch: 1
