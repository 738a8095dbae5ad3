# Eq. 50-52, from the paper's start pose q(0) = [0.75, -0.1, pi/2].
_target_: mobile_nn.trajectories.Lemniscate
period: 10.0
amplitude_x: 0.75
amplitude_y: 1.0
centre: [0.75, 0.0]
q0: [0.75, -0.1, 1.5707963267948966]
difference: forward        # forward (exact tracking reachable) | backward (eq. 52 as printed)
