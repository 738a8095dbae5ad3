# End-of-sweep summary: <sweep dir>/summary.json and summary.md list every job of a
# multirun with its objective, best first (mobile_nn/sweep.py). Enable with
# `hydra/callbacks=summary`; hparams_search=optuna enables it by itself. Single runs
# ignore it.
summary:
  _target_: mobile_nn.sweep.SweepSummary
  metrics: [tracking.mse, tracking.position_rmse]   # shown per job besides the objective
