# @package _global_
# The paper: the controller's gradient goes through the frozen learned predictor.
controller:
  jacobian: predictor
