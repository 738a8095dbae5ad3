# @package _global_
# Optuna search over the controller/predictor hyperparameters, minimising `objective`
# (default tracking.mse; a failed trial scores inf):
#   python scripts/train.py -m hparams_search=optuna [hydra.sweeper.n_trials=50]
# Needs `pip install 'mobile-nn[optuna]'` (hydra-optuna-sweeper 1.3.0, which pins optuna<3).
# The study lives in memory (storage: null): it ends with the command and cannot be resumed.
# optuna 2.10's database storage (hydra.sweeper.storage=sqlite:///...) does not work with
# SQLAlchemy 2.x, which is what pip resolves today; the trials are in the sweep dir anyway.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

hydra:
  hydra_logging:                # importing optuna 2.x imports alembic, which logs at INFO
    loggers:
      alembic:
        level: WARNING
  sweep:
    # trial number only: the sampled floats make override_dirname ~230 characters, near
    # the 255-byte limit of a file name; summary.json and the HParams tab list the values
    subdir: trial_${hydra.job.num}
  callbacks:                    # summary.json / summary.md in the sweep dir
    summary:
      _target_: mobile_nn.sweep.SweepSummary
  sweeper:
    direction: minimize
    study_name: mobile_nn
    storage: null
    n_trials: 20
    # trials launched per batch: the launcher's worker count when it has one
    # (hydra/launcher=joblib), else 1 so every trial sees all earlier results
    n_jobs: ${oc.select:hydra.launcher.n_jobs,1}
    max_failure_rate: 0.0       # failed jobs return inf instead of raising, so none count here
    sampler:
      seed: 0                   # the search is reproducible; change it for another one
      n_startup_trials: 10      # random trials before TPE takes over
    params:
      controller.smoothness_weight: tag(log, interval(0.0001, 0.03))
      controller.horizon: int(interval(1, 8))
      controller.model.hidden: int(interval(6, 16))
      predictor.hidden: int(interval(4, 12))
      predictor.context_gain_max: interval(1.0, 4.0)
      # alpha_range is a list, which a choice() cannot hold (the sweeper asserts scalar
      # choices); its upper bound is swept as a list element instead
      predictor.alpha_range.1: interval(0.3, 1.0)
