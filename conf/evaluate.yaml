# scripts/evaluate.py: run a controller (a trained neural one, or a classical baseline)
# on a trajectory under a scenario.
defaults:
  - _self_
  - robot: unicycle
  - controller: mlp
  - trajectory: lemniscate
  - scenario: default

run: null            # training run dir holding predictor.pt and controller.pt (neural controller)
seed: 0
dtype: float64
threads: 1
progress: true
figures: true
animate: false       # write rollout.gif

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: outputs/eval-multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
