# @package _global_
# Training on a random draw of trajectories (kinds, sizes, periods, start poses) so the
# controller generalises. Headings wind past any box on circles, so the predictor takes
# cos/sin of theta here (features: trig); the controller's inputs are body-frame errors.
trajectory:
  _target_: mobile_nn.trajectories.Mixed
  kinds: [lemniscate, circle, figure8, sinusoid, line, rounded_square]
  n: 16                     # references per training rollout (member 0: the paper's lemniscate)
  steps: 100
  period_range: [8.0, 20.0]
  scale_range: [0.6, 1.2]
  start_noise: [0.1, 0.1, 0.3]
  first: lemniscate
  seed: 0
predictor:
  features: trig
