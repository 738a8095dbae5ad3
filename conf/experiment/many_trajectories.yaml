# @package _global_
# The paper's MLP (no feedforward) for many trajectories: trained on a random draw of
# references (circles, figure-8s, sinusoids, lines, rounded squares and the lemniscate, with
# start offsets), for longer. experiment=any_trajectory (the chord feedforward) tracks every
# shape closer, in the default's training time. Measured by scripts/compare.py: see the docs'
# comparison page.
defaults:
  - override /trajectory: mixed
# float64: in float32 the 8-step Gauss-Newton solves ended worse (seeds 0-2: circle 3.3 mm,
# rounded square 2.1, figure-8 3.7, offset starts 4.9, lemniscate 2.0e-4)
dtype: float64
controller:
  epochs: 240   # best epoch still the last at 240: lemniscate 1.28e-4, offset starts 2.8 mm, against 1.58e-4 and 3.4 mm at 120
  horizon: 8   # an 8-step lookahead: rounded square 1.8 mm and offset starts 3.6 mm, against 2.1 and 4.8 mm at 5 steps
  # one start: the restarts pick by the first training robot's tracking, the lemniscate's,
  # and on mixed references that pick (4 starts, 3 epochs each, 5-step loss) was worse on the
  # other shapes (circle 3.7 mm and rounded square 4.8 mm, against 1.6 and 2.1 mm from the run's own draw)
  restarts: 1
  # the default's 0.005: lemniscate 1.80e-4, circle 2.0 mm, rounded square 1.5, figure-8 3.1,
  # offset starts 3.5 (against 1.58e-4, 1.9, 1.8, 2.8 and 3.4 mm at 0.003; seeds 0-2)
  smoothness_weight: 0.003
