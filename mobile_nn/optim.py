"""Training-stage settings shared by the identification and controller trainers."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import torch

from .checks import is_real
from .errors import Diverged

__all__ = ["StageConfig", "make_optimizer", "lr_at", "check_finite"]

SCHEDULES = ("constant", "cosine")
GRADIENTS = ("truncated", "full")
UNITS = ("network", "physical")


@dataclass(frozen=True)
class StageConfig:
    """One training stage.

    Args:
        epochs: passes over the data (identification) or the reference (controller).
        lr: learning rate (the paper's eta).
        optimizer: a factory ``optimizer(params, lr=...)``: a ``torch.optim`` class (or a
            partial of one, from a config's ``_target_`` + ``_partial_``), or
            :class:`~mobile_nn.lm.LevenbergMarquardt` (``updates_per_epoch`` iterations per
            epoch on the stage's residuals over the whole data).
        mode: ``batched`` (updates from every pattern's loss at once) or ``per_pattern`` (one
            update per pattern / control step, the paper's online rule).
        gradient: identification with ``batched``: ``truncated``: the recurrent state (and
            the fed-back pose) recorded in a no-gradient pass is an input, as in eq. 15-26;
            ``full``: backpropagation through each sequence's whole recurrence.
        schedule, lr_final: ``constant``, or ``cosine`` decay of lr to ``lr * lr_final``.
        keep_best: restore the weights of the epoch with the lowest monitored MSE.
        updates_per_epoch: with ``batched``, split the patterns into this many
            consecutive chunks, one update each.
        error_units: identification only: the units of eq. 14's pose error, ``network``
            (each component over its largest one-step increment, so x, y and theta weigh
            alike) or ``physical`` (m and rad, the units the reported MSEs are in).
        stop_at_mse: controller stage only: stop early at the first epoch whose monitored
            closed-loop tracking MSE is <= this (None: run every epoch).
        patience: identification only: a member whose monitored MSE has not improved for
            this many epochs trains no further, and the stage ends when every member has
            stopped (None: run every epoch)."""

    epochs: int = 100
    lr: float = 0.01
    optimizer: Callable[..., Any] = torch.optim.Adam
    mode: str = "batched"
    gradient: str = "truncated"
    schedule: str = "constant"
    lr_final: float = 0.1
    keep_best: bool = True
    updates_per_epoch: int = 1
    stop_at_mse: float | None = None
    error_units: str = "network"
    patience: int | None = None

    def __post_init__(self):
        # each test checks the type first: a string gives this ValueError, never a TypeError
        for key, ok, what in (
                ("epochs", type(self.epochs) is int and self.epochs >= 0, "a non-negative integer"),
                ("lr", is_real(self.lr) and self.lr > 0, "a positive finite number"),
                ("optimizer", callable(self.optimizer), "an optimiser factory (_target_ + _partial_)"),
                ("mode", self.mode in ("batched", "per_pattern"), "'batched' or 'per_pattern'"),
                ("gradient", self.gradient in GRADIENTS, f"one of {GRADIENTS}"),
                ("schedule", self.schedule in SCHEDULES, f"one of {SCHEDULES}"),
                ("lr_final", is_real(self.lr_final) and 0 < self.lr_final <= 1, "in (0, 1]"),
                ("updates_per_epoch", type(self.updates_per_epoch) is int and self.updates_per_epoch >= 1,
                 "an integer >= 1"),
                ("error_units", self.error_units in UNITS, f"one of {UNITS}"),
                ("keep_best", isinstance(self.keep_best, bool), "true or false"),
                ("patience", self.patience is None or (type(self.patience) is int and self.patience >= 1),
                 "an integer >= 1 or null"),
                ("stop_at_mse", self.stop_at_mse is None or (is_real(self.stop_at_mse) and self.stop_at_mse > 0),
                 "a positive finite number or null")):
            if not ok:
                raise ValueError(f"{key} must be {what}, got {getattr(self, key)!r}")


def make_optimizer(params, cfg: StageConfig):
    """The stage's optimiser on ``params`` at the stage's learning rate."""
    return cfg.optimizer(params, lr=cfg.lr)


def is_residual_optimizer(opt) -> bool:
    """Whether ``opt`` steps on residuals (Levenberg-Marquardt) rather than on .grad."""
    return hasattr(opt, "step") and getattr(opt, "needs_residuals", False)


def lr_at(cfg: StageConfig, epoch: int) -> float:
    """Learning rate for 0-based ``epoch``."""
    if cfg.schedule == "constant" or cfg.epochs <= 1:
        return cfg.lr
    f = cfg.lr_final
    return cfg.lr * (f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * epoch / (cfg.epochs - 1))))


def check_finite(loss, params, stage, ep):
    """Raise Diverged unless the loss and every gradient are finite."""
    # one reduction and one host sync for the loss and every gradient
    grads = [p.grad.reshape(-1) for p in params if p.grad is not None]
    if bool(torch.isfinite(torch.cat([loss.detach().reshape(-1)] + grads)).all()):
        return
    bad = ~torch.isfinite(loss.detach().reshape(-1))
    if bool(bad.any()):
        who = f" (member {int(bad.nonzero()[0])})" if loss.numel() > 1 else ""
        raise Diverged(stage, ep, f"non-finite loss {float(loss.detach().reshape(-1)[bad][0])}{who}")
    raise Diverged(stage, ep, "non-finite gradient")
