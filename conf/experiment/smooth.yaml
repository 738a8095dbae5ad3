# @package _global_
# Commands smoother than Kanayama's law at 1.3x NMPC's tracking: the lookahead preset with a
# larger change-of-command weight (0.5 w |du - du_ref|^2, the change beyond the reference's own).
# Measured by scripts/compare.py over seeds 0-2: see the docs' comparison page.
defaults:
  - lookahead
controller:
  smoothness_weight: 0.02
