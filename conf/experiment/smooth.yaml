# @package _global_
# Commands smoother than Kanayama's law: the lookahead preset with a larger change-of-command
# weight (0.5 w |du - du_ref|^2, the change beyond the reference's own). Over seeds 0-2:
# smoothness 0.0362 (Kanayama 0.0370, NMPC 0.0391) at tracking MSE 1.23e-4 (1.31x NMPC's
# 9.42e-5), and 1.12x NMPC under the 1.0 m/s bound. Measured by scripts/compare.py: see the
# docs' comparison page.
defaults:
  - lookahead
controller:
  smoothness_weight: 0.02
