# The paper's recipe: per-pattern gradient descent, eta = 0.1, 1900 then 3357 epochs.
restarts: 1
restart_epochs: 10
series_parallel:
  epochs: 1900
  lr: 0.1
  optimizer:
    _target_: torch.optim.SGD
    _partial_: true
  mode: per_pattern
  gradient: truncated
  error_units: network
  schedule: constant
  lr_final: 1.0
  keep_best: false
  patience: null
  updates_per_epoch: 1
parallel:
  epochs: 3357
  lr: 0.1
  optimizer:
    _target_: torch.optim.SGD
    _partial_: true
  mode: per_pattern
  gradient: truncated
  error_units: network
  schedule: constant
  lr_final: 1.0
  keep_best: false
  patience: null
  updates_per_epoch: 1
