_target_: mobile_nn.trajectories.Sinusoid
period: 10.0          # s per oscillation of y
amplitude: 0.5        # m
speed: 0.19           # m/s along x
start: [-0.2, 0.0]
q0: null
difference: forward
