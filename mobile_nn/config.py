"""Typed settings of a training run: what the library below the config edge sees
(:mod:`mobile_nn.app` validates the composed config once and builds these)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from .optim import StageConfig

__all__ = ["ControllerTraining", "RunConfig", "DTYPES"]

DTYPES = {"float64": torch.float64, "float32": torch.float32}


@dataclass(frozen=True)
class ControllerTraining:
    """How the controller is trained (the stage's optimiser settings in ``stage``).

    Args:
        stage: epochs, optimiser, schedule, chunks per epoch, keep-best, early stop.
        frame: ``exact`` gradient of eq. 32, or eq. 42/48 as printed (``literal``).
        jacobian: ``predictor`` (the paper) or ``plant`` (ablation: the true kinematics).
        horizon: H-step predictive loss through the frozen model (1: the paper's greedy loss).
        smoothness_weight: weight of 0.5 |du - du_ref|^2 (change of command beyond the reference's; 0: none).
        train_periods: reference periods per training rollout.
        train_robots: robots per training rollout; the first starts at q(0).
        start_noise: std of the other robots' start-pose offsets (m, m, rad).
        q0_weight, select: the weight in the loss of the first robot (from q(0)); what keep-best compares.
        restarts, restart_epochs: initial controllers tried per member (1: the run's own
            draw only); the epochs they train for before the best is kept."""

    stage: StageConfig = field(default_factory=StageConfig)
    frame: str = "exact"
    jacobian: str = "predictor"
    horizon: int = 1
    smoothness_weight: float = 0.0
    train_periods: float = 1.0
    train_robots: int = 1
    start_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q0_weight: float = 1.0
    select: str = "mse"
    restarts: int = 1
    restart_epochs: int = 5


@dataclass(frozen=True)
class RunConfig:
    """One training run (``population`` > 1: seeds ``seed``, ``seed + 1``, ... as one batch).

    Args:
        seed, population: the first member's seed; the number of members.
        dtype, threads: ``float64`` or ``float32``; torch intra-op threads.
        progress, figures: tqdm bars; write figures/ (and add them to TensorBoard).
        validation_sequences: held-out excitation sequences.
        checkpoint_every: epochs between stage checkpoints (0: end of stage only).
        kill_after: fault injection for tests, ``"<stage>:<epoch>"``.
        restarts, restart_epochs: initial predictors tried per member (1: the run's own draw
            only); the series-parallel epochs they get before the best is kept.
        series_parallel, parallel: the identification stages.
        controller: the controller's training.
        hparams: the flat hyperparameters recorded in TensorBoard."""

    seed: int = 0
    population: int = 1
    dtype: str = "float64"
    threads: int = 1
    progress: bool = True
    figures: bool = True
    validation_sequences: int = 1
    checkpoint_every: int = 25
    kill_after: str | None = None
    restarts: int = 1
    restart_epochs: int = 10
    series_parallel: StageConfig = field(default_factory=StageConfig)
    parallel: StageConfig = field(default_factory=StageConfig)
    controller: ControllerTraining = field(default_factory=ControllerTraining)
    hparams: dict[str, Any] = field(default_factory=dict)

    @property
    def torch_dtype(self) -> torch.dtype:
        return DTYPES[self.dtype]

    @property
    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.population)]
