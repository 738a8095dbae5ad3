# @package _global_
# The paper's data and networks with this project's optimisers: one 125-pattern excitation
# sequence, the 5-6-6-3 Elman predictor on the paper's inputs [VR, VL, x, y, theta], then
# Levenberg-Marquardt in both stages, the parallel one through the whole free run and on
# the error in m and rad (the units of the paper's MSE). Answers
# whether the paper's free-run figure (7.3e-6) is reachable on its own data; the held-out
# free run (predictor.validation_parallel_mse) says what such a fit is worth.
dtype: float64             # the paper's figure is ~1e-6: fitted in double precision, as it was measured
excitation:
  n_sequences: 1
predictor:
  features: pose
identification:
  restarts: 4
  series_parallel:
    epochs: 40
  parallel:
    epochs: 40
    lr: 1.0
    gradient: full
    error_units: physical  # minimise the free run's error in m and rad, the units of the paper's figure
    updates_per_epoch: 5
    patience: null         # every epoch: this stage does lower the free run
    optimizer:
      _target_: mobile_nn.lm.LevenbergMarquardt
      _partial_: true
      damping: 0.01
