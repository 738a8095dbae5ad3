# @package _global_
# A controller for any trajectory, trained on the lemniscate alone: its output is the
# reference chord's own wheel speeds plus a learned feedback correction that vanishes on the
# reference (controller.model.feedforward), so what it learns holds on other curves; with the
# 8-step lookahead of experiment=lookahead, in float64. Over seeds 0-2 (scripts/compare.py):
# the circle exact, the rounded square and the figure-8 within 0.4 mm, 0.7 mm from offset
# starts, the lemniscate at 1.02e-4 (1.08x NMPC) and 1.38x NMPC under a 1.0 m/s bound, in
# 46-49 s of controller training; the docs' comparison page has the rest.
# controller.model.feedforward=true alone, on the default's 12 s recipe: every shape within
# 0.4 mm too and 1.08e-4, but 1.58x NMPC under the bound.
# (experiment=many_trajectories: the paper's MLP trained on a random mix of shapes.)
dtype: float64
controller:
  model:
    feedforward: true
  horizon: 8
  epochs: 90
