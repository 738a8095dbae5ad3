# @package _global_
# Ablation: the gradient goes through the differentiable unicycle itself (the true
# kinematics), i.e. a perfect model; isolates what the learned predictor costs.
controller:
  jacobian: plant
