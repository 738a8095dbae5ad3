# Nonlinear MPC (CasADi) on the nominal Euler kinematics: a classical baseline, nothing to
# train. Needs `pip install casadi==3.8.2`. One solver is built at start-up and reused;
# each solve is warm-started from the previous solution shifted by one step; a failed
# solve counts in tracking.failed_solves and applies that shifted solution instead.
kind: nmpc
tracker:
  _target_: mobile_nn.baselines.NMPC
  horizon: 8         # steps (>= 1)
  L: ${robot.L}      # the nominal model's axle length
  Ts: ${robot.Ts}
  v_max: null        # wheel-speed bound |V_R|, |V_L| <= v_max (m/s), a hard constraint; null = off
  w_pos: 1.0         # weight of |p_r - p|^2 per predicted step
  w_theta: 1.0       # weight of wrap(theta_r - theta)^2
  w_terminal: 1.0    # multiplies the pose weights at the last step
  w_u: 0.001         # weight of |u - u_ff|^2 (deviation from the reference's feedforward)
  w_du: 0.001        # weight of |u(j) - u(j-1)|^2 (u(-1): the previous command)
  solver: sqp_qrqp   # sqp_qrqp | sqp_qpoases | sqp_osqp | ipopt (see docs)
  hessian: exact     # exact | gauss-newton (SQP solvers only)
  max_iter: 100
  tol: 1.0e-8        # ipopt only
