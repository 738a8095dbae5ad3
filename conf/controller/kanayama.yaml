# Kanayama et al. (ICRA 1990) tracking law: a classical baseline, nothing to train.
#   v = v_r cos(e_theta) + K_x e_x,  omega = omega_r + v_r (K_y e_y + K_theta sin(e_theta))
# on the robot-frame error e = robot_frame_error(q_r(k), q(k)). Gains tuned once on the
# paper's lemniscate from q(0) (benchmarks/tune_kanayama.py; docs/baselines.md).
kind: kanayama
tracker:
  _target_: mobile_nn.baselines.Kanayama
  K_x: 5.0
  K_theta: 8.0
  K_y: null          # null: critically damped K_theta^2 / 4 (= 16)
  L: ${robot.L}      # the nominal model's axle length
  v_max: null        # wheel-speed bound (m/s), the command is scaled down as a whole; null = off
  target: current    # current: q_r(k) with v_r(k), omega_r(k) | next: q_r(k+1) (worse, see docs)
