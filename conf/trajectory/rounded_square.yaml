_target_: mobile_nn.trajectories.RoundedSquare
period: 20.0          # s per lap
side: 1.6             # m
corner_radius: 0.3    # m (continuous heading)
centre: [0.75, 0.0]
q0: null
difference: forward
