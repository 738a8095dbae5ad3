"""Plain gradient descent (the paper's rule) as ``torch.optim.SGD`` computes it on the CPU,
without torch.optim (see :mod:`mobile_nn.optimizer`)."""
from __future__ import annotations

from typing import Sequence

import torch

from .optimizer import TensorOptimizer

__all__ = ["SGD"]


class SGD(TensorOptimizer):
    """w <- w - lr * dL/dw: ``torch.optim.SGD`` without momentum, dampening, weight decay
    or maximize, whose CPU (single-tensor) path is ``p.add_(grad, alpha=-lr)`` per tensor.

    Args:
        params: tensors to optimise.
        lr: learning rate (the paper's eta).
    """

    def __init__(self, params: Sequence[torch.Tensor], lr: float = 1e-3):
        super().__init__(params)
        self.param_groups = [{"lr": float(lr)}]

    @torch.no_grad()
    def step(self) -> None:
        lr = self.param_groups[0]["lr"]
        for p in self.params:
            if p.grad is not None:
                p.add_(p.grad, alpha=-lr)

    def state_dict(self) -> dict:
        return {"param_groups": [dict(self.param_groups[0])]}

    def load_state_dict(self, sd: dict) -> None:
        self.param_groups[0]["lr"] = float(sd["param_groups"][0]["lr"])  # torch.optim.SGD's too
