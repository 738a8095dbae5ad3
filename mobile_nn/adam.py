"""Adam as torch.optim.Adam(foreach=True) computes it, without torch.optim (see
:mod:`mobile_nn.optimizer`): the same ``torch._foreach_*`` calls in the same order, so its
iterates are torch's bit for bit (``tests/test_optim.py`` checks it against
``torch.optim.Adam``).
"""
from __future__ import annotations

from typing import Sequence

import torch

from .optimizer import TensorOptimizer

__all__ = ["Adam"]


class Adam(TensorOptimizer):
    """Adam (Kingma and Ba), no weight decay or amsgrad, as torch's foreach path.

    Args:
        params: tensors to optimise (a stacked population's too: the update is elementwise).
        lr: learning rate.
        betas: moment decay rates.
        eps: denominator guard.
    """

    def __init__(self, params: Sequence[torch.Tensor], lr: float = 1e-3, betas=(0.9, 0.999), eps: float = 1e-8):
        super().__init__(params)
        self.param_groups = [{"lr": float(lr), "betas": tuple(float(b) for b in betas), "eps": float(eps)}]
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.steps = [torch.tensor(0.0) for _ in self.params]

    @torch.no_grad()
    def step(self) -> None:
        g = self.param_groups[0]
        lr, (b1, b2), eps = g["lr"], g["betas"], g["eps"]
        idx = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not idx:
            return
        ps = [self.params[i] for i in idx]
        grads = [p.grad for p in ps]
        m = [self.exp_avg[i] for i in idx]
        v = [self.exp_avg_sq[i] for i in idx]
        steps = [self.steps[i] for i in idx]
        torch._foreach_add_(steps, torch.tensor(1.0), alpha=1.0)
        torch._foreach_lerp_(m, grads, 1 - b1)
        torch._foreach_mul_(v, b2)
        torch._foreach_addcmul_(v, grads, grads, 1 - b2)
        bc1 = [1 - b1 ** s.item() for s in steps]
        bc2 = [1 - b2 ** s.item() for s in steps]
        step_size = [(lr / bc) * -1 for bc in bc1]
        bc2_sqrt = [bc ** 0.5 for bc in bc2]
        den = torch._foreach_sqrt(v)
        torch._foreach_div_(den, bc2_sqrt)
        torch._foreach_add_(den, eps)
        torch._foreach_addcdiv_(ps, m, den, step_size)

    def state_dict(self) -> dict:
        return {"param_groups": [dict(self.param_groups[0])],
                "exp_avg": [t.clone() for t in self.exp_avg], "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
                "steps": [t.clone() for t in self.steps]}

    def load_state_dict(self, sd: dict) -> None:
        pg = dict(sd["param_groups"][0])
        pg["betas"] = tuple(pg["betas"])
        self.param_groups[0].update(pg)
        for name in ("exp_avg", "exp_avg_sq", "steps"):
            for dst, src in zip(getattr(self, name), sd[name]):
                dst.copy_(src)
