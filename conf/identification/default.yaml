# Offline identification: series-parallel, then parallel (eq. 14).
series_parallel:
  epochs: 100              # each epoch: record the context states, then L-BFGS on all patterns
  lr: 1.0
  optimizer: lbfgs         # adam | sgd | lbfgs
  mode: batched            # batched | per_pattern (the paper's rule)
  schedule: constant
  lr_final: 1.0
  keep_best: true
  updates_per_epoch: 20    # L-BFGS iterations per epoch
parallel:
  epochs: 100
  lr: 0.0005
  optimizer: adam
  mode: batched
  schedule: constant
  lr_final: 1.0
  keep_best: true
  updates_per_epoch: 1
