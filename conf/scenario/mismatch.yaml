# 10% model mismatch: the true axle is 10% longer and the right wheel 10% faster.
defaults:
  - default
name: mismatch
mismatch:
  L: 0.1
  right_wheel: 0.1
