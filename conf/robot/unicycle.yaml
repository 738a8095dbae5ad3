# Differential drive of eq. 2-4 (forward Euler).
_target_: mobile_nn.robot.Unicycle
L: 0.306   # m, distance between the wheels
Ts: 0.1    # s, sample time
