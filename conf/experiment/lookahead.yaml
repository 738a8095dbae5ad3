# @package _global_
# The controller that tracks the paper's lemniscate best: an 8-step lookahead through the
# frozen predictor (the NMPC baseline's horizon) and twice the epochs, in float64. Over
# seeds 0-2 it reaches tracking MSE 1.03e-4 (the default: 1.21e-4; NMPC 9.42e-5) and
# settles to 1.95 mm from offset starts, with a 30-32 s controller stage (restarts
# included), at the price of rougher commands (smoothness 0.0441; Kanayama 0.0370;
# experiment=smooth trades the other way). In float32 the same recipe ended at 1.12e-4
# (before the current change-of-command penalty): the 8-step Gauss-Newton solves need the
# precision. Measured by scripts/compare.py: see the docs' comparison page.
dtype: float64
controller:
  horizon: 8
  epochs: 90
  smoothness_weight: 0.001   # 0.003: 1.01e-4 but 2.1 mm from offset starts; 0: 1.05e-4, 1.90 mm
