# @package _global_
# The controller that tracks the paper's lemniscate best: an 8-step lookahead through the
# frozen predictor (the NMPC baseline's horizon) and twice the epochs. Over seeds 0-2 it
# reaches tracking MSE 1.03e-4 (the default: 1.17e-4; NMPC 9.42e-5) with a 43-47 s
# controller stage (the default: ~11 s), at the price of rougher commands (smoothness
# 0.042 against 0.039). Measured by scripts/compare.py: see the docs' comparison page.
controller:
  horizon: 8
  epochs: 90
