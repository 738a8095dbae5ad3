# @package _global_
# A controller for any trajectory, trained on the lemniscate alone: its output is the
# reference chord's own wheel speeds plus a learned feedback correction that vanishes on the
# reference (controller.model.feedforward), so what it learns holds on other curves; with the
# 8-step lookahead of experiment=lookahead, in float64, 16 training robots, 3 initial
# controllers tried for 10 epochs each (under the bound, 5 epochs kept one that settles in a
# local minimum) and 25 more for the one kept: the 55 epochs the earlier 4 x 5 + 35 took.
# The excitation reaches 2.4 m/s: catching up from q(0) takes an outer wheel to ~2.3 m/s,
# where a predictor identified on the default's 1.4 m/s would extrapolate.
# The robot that starts at q(0) weighs 128 in the loss (the other 15, spread around it,
# regularise), and keep-best and the restarts compare the closed-loop MSE plus the
# change-of-command term (select: objective), so of epochs that track alike the smoother is
# kept: smoothness as Kanayama's without the narrow starts that cost the bound.
# Over seeds 0-2 (scripts/compare.py): the lemniscate at 1.049e-4 (1.11x NMPC) at
# smoothness 0.03694 (Kanayama 0.03698), the circle exact, the rounded square 1.1 mm and the
# figure-8 0.6 mm off, 0.68 / 0.65 mm from offset starts, 1.06x NMPC under a 1.0 m/s bound
# (1.10x over 16 seeds, through the soft bound's knee), and adapting online 8.1 mm under the
# mismatch; the docs' comparison page has the rest.
# controller.model.feedforward=true alone, on the default's 12 s recipe: every shape within
# 0.4 mm too and 1.10e-4, and 1.22x NMPC under the bound.
# (experiment=many_trajectories: the paper's MLP trained on a random mix of shapes.)
dtype: float64
excitation:
  level_range: [-0.5, 2.4]
  box: [[-1.0, -2.0, -6.5], [2.5, 2.0, 3.5]]
controller:
  model:
    feedforward: true
  horizon: 8
  epochs: 25
  restarts: 3
  restart_epochs: 10
  train_robots: 16
  smoothness_weight: 0.0068
  q0_weight: 128
  select: objective
