"""Exceptions the entry points turn into one-line messages and non-zero exits."""
from __future__ import annotations

__all__ = ["ConfigError", "Diverged", "CheckpointError"]


class ConfigError(ValueError):
    """A configuration value is out of its allowed range (message names the key)."""


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unsafe or does not fit the configured model."""


class Diverged(RuntimeError):
    """Training produced a non-finite loss, gradient or metric."""

    def __init__(self, stage: str, step: int, why: str):
        self.stage, self.step, self.why = stage, step, why
        super().__init__(f"training diverged in stage {stage!r} at step {step}: {why}")
