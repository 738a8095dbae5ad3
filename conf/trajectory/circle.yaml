_target_: mobile_nn.trajectories.Circle
period: 15.0          # s per lap
radius: 0.8           # m
centre: [0.75, 0.0]
direction: 1          # 1 counter-clockwise, -1 clockwise
phase: 0.0            # rad, where on the circle it starts
q0: null              # null: start on the reference's first pose
difference: forward
