"""The project's Adam is torch.optim.Adam(foreach=True), bit for bit."""
import math

import torch

from mobile_nn.adam import Adam
from mobile_nn.optim import StageConfig, make_optimizer


def _run(make, steps=200, split=None):
    g = torch.Generator().manual_seed(0)
    W = [torch.randn(11, 8, generator=g, dtype=torch.float64).requires_grad_(),
         torch.randn(11, generator=g, dtype=torch.float64).requires_grad_()]
    x = torch.randn(50, 8, generator=g, dtype=torch.float64)
    opt = make(W)
    for ep in range(steps):
        if ep == split:  # a resume: a new optimiser from the saved state
            sd = opt.state_dict()
            opt = make(W)
            opt.load_state_dict(sd)
        for group in opt.param_groups:
            group["lr"] = 0.015 * (0.5 + 0.5 * math.cos(math.pi * ep / steps))
        opt.zero_grad(set_to_none=True)
        (torch.tanh(x @ W[0].mT + W[1]) ** 2).mean().backward()
        opt.step()
    return [w.detach() for w in W]


def test_adam_equals_torch_bit_for_bit():
    ours = _run(lambda p: Adam(p, lr=0.015))
    theirs = _run(lambda p: torch.optim.Adam(p, lr=0.015, foreach=True))
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)


def test_adam_state_dict_resume_is_exact():
    for a, b in zip(_run(lambda p: Adam(p, lr=0.015)), _run(lambda p: Adam(p, lr=0.015), split=77)):
        assert torch.equal(a, b)


def test_make_optimizer_kinds():
    p = [torch.zeros(3, requires_grad=True)]
    assert isinstance(make_optimizer(p, StageConfig(optimizer="adam")), Adam)
    assert type(make_optimizer(p, StageConfig(optimizer="sgd"))) is torch.optim.SGD
