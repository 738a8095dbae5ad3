# Default run: the paper's pipeline with a recipe that works (docs/paper.md).
defaults:
  - _self_
  - robot: unicycle
  - excitation: hybrid_prbs
  - predictor: elman
  - identification: default
  - controller: mlp
  - jacobian: predictor
  - trajectory: lemniscate
  - experiment: null
  - hparams_search: null
  - override hydra/callbacks: summary   # summary.md / summary.json at the end of every sweep

seed: 0
population: 1           # N > 1: train N seeds (seed, seed+1, ...) as one batched run (vmap over the members)
dtype: float32          # float32 | float64 (float32: half the time, the same tracking over 16 and 64 seeds; docs/configuration.md)
threads: 1              # torch intra-op threads; tiny networks run fastest on one
progress: true          # tqdm bar per training stage
figures: true           # write figures/ (and add them to TensorBoard)
validation_sequences: 5 # held-out excitation sequences for predictor.validation_* (>= 1)
objective: tracking.mse # what train.py returns to a sweeper
resume: null            # a run dir: continue that run where it stopped (its own config)
checkpoint:
  every: 25             # epochs between crash-safe stage checkpoints (0: end of stage only)
debug:
  kill_after: null      # fault injection for tests, "<stage>:<epoch>": SIGKILL after that checkpoint

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [hydra.run.dir, hydra.sweep.dir]
