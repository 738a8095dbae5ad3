# @package _global_
# The whole pipeline with tiny epoch counts: seconds, for tests and quick checks.
excitation:
  n_sequences: 2
  n_patterns: 40
  batch: 4000
identification:
  restart_epochs: 2
  series_parallel:
    epochs: 5
  parallel:
    epochs: 2
controller:
  epochs: 3
  restart_epochs: 1
  train_periods: 0.3
