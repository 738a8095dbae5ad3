# @package _global_
# A controller for any trajectory: trained on a random draw of references (circles, figure-8s,
# sinusoids, lines, rounded squares and the lemniscate, with start offsets), for longer.
# Measured by scripts/compare.py against the lemniscate-only default: see the docs'
# comparison page.
defaults:
  - override /trajectory: mixed
controller:
  epochs: 120
