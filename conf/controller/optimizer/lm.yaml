# Levenberg-Marquardt on the controller's H-step residuals. Its damping floor is a trust
# region: each epoch's poses were visited with the previous weights, and a full
# Gauss-Newton step would leave them behind.
_target_: mobile_nn.lm.LevenbergMarquardt
_partial_: true
damping: 0.3
damping_min: 0.3
