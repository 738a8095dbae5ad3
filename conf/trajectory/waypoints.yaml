# A smooth spline through the points, driven at constant speed.
_target_: mobile_nn.trajectories.Waypoints
points: [[0.0, -0.8], [0.8, -0.4], [1.4, 0.4], [0.6, 0.9], [0.0, 0.3]]
speed: 0.25           # m/s
period: null          # null: the time from the first point to the last
q0: null
difference: forward
