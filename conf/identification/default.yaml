# Offline identification: series-parallel, then parallel (eq. 14).
series_parallel:
  epochs: 600
  lr: 0.05
  optimizer: adam
  mode: batched            # batched | per_pattern (the paper's rule)
  schedule: cosine
  lr_final: 0.02
  keep_best: true
  updates_per_epoch: 5
parallel:
  epochs: 100
  lr: 0.0005
  optimizer: adam
  mode: batched
  schedule: constant
  lr_final: 1.0
  keep_best: true
  updates_per_epoch: 1
