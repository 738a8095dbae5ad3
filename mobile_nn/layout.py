"""Feature-major results for the few ops that would otherwise make them robot-major.

Tensors keep their features on the last dimension, (..., robots, features), but the
closed loop runs fastest when each feature's values for all robots sit together in
memory: an elementwise op with a per-feature parameter then runs over one long row per
feature, instead of over a short row of 2-11 features per robot (what that is worth:
``benchmarks/rollout_throughput.py``). Elementwise ops keep their inputs' layout;
concatenation, stacking and matrix products do not, so the models and the robot build
their features through these. On a single pose (no robot axis) they are the plain ops."""
from __future__ import annotations

from typing import Sequence

import torch

__all__ = ["feature_major", "zeros", "cat_features", "stack_features", "linear", "stack_steps"]


def feature_major(x: torch.Tensor) -> torch.Tensor:
    """``x`` (..., robots, F) with its values laid out feature-major (a copy unless they are)."""
    return x if x.dim() < 2 else x.mT.contiguous().mT


def zeros(like: torch.Tensor, batch_shape: Sequence[int], n: int) -> torch.Tensor:
    """Zeros (*batch_shape, n) of ``like``'s dtype, feature-major."""
    b = tuple(batch_shape)
    return like.new_zeros(b + (n,)) if not b else like.new_zeros(b[:-1] + (n, b[-1])).mT


def cat_features(xs: Sequence[torch.Tensor]) -> torch.Tensor:
    """``torch.cat(xs, -1)``, feature-major."""
    if xs[0].dim() < 2:
        return torch.cat(tuple(xs), -1)
    return torch.cat([x.mT for x in xs], -2).mT


def stack_features(xs: Sequence[torch.Tensor]) -> torch.Tensor:
    """``torch.stack(xs, -1)``, feature-major."""
    return cat_features([x[..., None] for x in xs])


def linear(x: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """``x @ W.mT``, computed as ``(W @ x.mT).mT`` so the result stays feature-major."""
    return x @ W.mT if x.dim() < 2 else (W @ x.mT).mT


def stack_steps(xs: Sequence[torch.Tensor]) -> torch.Tensor:
    """``torch.stack(xs, -2)`` for per-step records (..., F): (..., steps, F), laid out
    steps-major so that each step's record is one contiguous block copy."""
    if xs[0].dim() < 2:
        return torch.stack(tuple(xs), -2)
    return torch.stack([x.mT for x in xs], 0).mT.movedim(0, -2)
