_target_: mobile_nn.trajectories.Line
period: 10.0          # s, the length of one 'period' of a run
start: [-0.2, -0.8]
heading: 0.7          # rad
speed: 0.25           # m/s
q0: null
difference: forward
