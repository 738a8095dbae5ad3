# @package _global_
# A controller for any trajectory, trained on the lemniscate alone as the default is: its
# output is the reference chord's own wheel speeds plus a learned feedback correction that
# vanishes on the reference (controller.model.feedforward), so what it learns holds on other
# curves. Measured by scripts/compare.py against the default: see the docs' comparison page.
# (experiment=many_trajectories, the paper's MLP trained on a random mix of shapes for 240
# epochs, came within 1.5-2.8 mm in 2-4 min.)
controller:
  model:
    feedforward: true
