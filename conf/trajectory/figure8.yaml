# Gerono's lemniscate x = cx + a cos(wt), y = cy + (a/2) scale_y sin(2wt)
_target_: mobile_nn.trajectories.Figure8
period: 12.0
amplitude: 0.9
scale_y: 1.6
centre: [0.75, 0.0]
q0: null
difference: forward
