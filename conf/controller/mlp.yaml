# MLP controller 8-11-2 (eq. 27-31), trained online through the frozen predictor.
defaults:
  - optimizer: lm          # controller/optimizer=lm | adam | sgd (conf/controller/optimizer/)
  - _self_
kind: neural
model:
  _target_: mobile_nn.models.mlp.MLPController
  _partial_: true
  name: mlp
  hidden: 11
  inputs: error            # error: body-frame errors (invariant) | paper: absolute poses
  activation: bipolar
  init_scale: 0.5
  v_max: ${..v_max}
  bound_knee: 0.9          # under v_max: commands pass unchanged up to 0.9 v_max, then a tanh tail to it (0: v_max*tanh(u/v_max))
  feedforward: false       # true: the reference chord's wheel speeds + a learned correction that is zero on it
  L: ${robot.L}
  Ts: ${robot.Ts}
v_max: null                # actuator bound (m/s): outputs pass through a soft bound (model.bound_knee), in training too
epochs: 45                 # one epoch = one rollout along the reference, then updates_per_epoch updates
lr: 1.0
mode: batched              # batched | per_pattern (one SGD step per control step, the paper)
schedule: constant
lr_final: 1.0
keep_best: true            # keep the epoch with the lowest closed-loop tracking MSE
restarts: 4                # initial controllers tried per run, each trained for restart_epochs;
restart_epochs: 5          #   the one tracking best is trained on (some draws start far off)
updates_per_epoch: 1
frame: exact               # exact | literal (eq. 42/48 as printed)
jacobian: predictor        # predictor (the paper) | plant (ablation: true kinematics); or jacobian=plant
horizon: 5                 # H-step predictive loss through the frozen model (1 = the paper's greedy loss)
smoothness_weight: 0.005   # weight of 0.5 |du - du_ref|^2 (m/s): the change of command beyond the reference's own (0 = the paper's loss)
train_periods: 1
train_robots: 8            # robots per training rollout; the first starts at q(0)
start_noise: [0.1, 0.1, 0.3]  # std of the other robots' start-pose offsets (m, m, rad)
q0_weight: 1               # weight in the loss of the first robot's terms (from q(0)); the others' is 1
select: mse                # what keep_best and restarts compare: mse (closed-loop tracking MSE) | objective (+ smoothness_weight x excess change of command)
# evaluation (scripts/evaluate.py): keep learning online through the frozen predictor
adapt: false
adapt_lr: 0.0003           # Adam; 0.001 tracked the nominal lemniscate 3x worse than fixed weights (8.0 mm vs 2.4)
adapt_optimizer: adam      # adam | sgd (the paper's rule)
adapt_error: measured      # measured (real error, predictor Jacobian) | model (eq. 32)
adapt_delay: 0             # samples before a command moves the robot (1 behind a velocity loop)
