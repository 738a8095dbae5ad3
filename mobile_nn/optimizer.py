"""The small base the project's optimisers share (Adam, SGD, BatchedLBFGS).

They exist because constructing any ``torch.optim.Optimizer`` in torch 2.13 imports
``torch._dynamo`` (its ``add_param_group`` is wrapped in ``torch._disable_dynamo``), about
one second of a run whose whole training takes a few; each issues the tensor calls
torch's would, so its iterates are torch's bit for bit (``tests/test_optim.py``).
"""
from __future__ import annotations

from typing import Sequence

import torch

__all__ = ["TensorOptimizer"]


class TensorOptimizer:
    """What the trainers use of an optimiser: ``param_groups[0]["lr"]``, ``zero_grad``,
    ``step``, ``state_dict`` and ``load_state_dict``.

    Args:
        params: the tensors to optimise.
    """

    def __init__(self, params: Sequence[torch.Tensor]):
        self.params = list(params)

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.zero_()
