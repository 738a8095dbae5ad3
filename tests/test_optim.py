"""The project's Adam and SGD are torch.optim.Adam(foreach=True) and torch.optim.SGD, bit for bit."""
import math

import torch

from mobile_nn.adam import Adam
from mobile_nn.optim import StageConfig, make_optimizer
from mobile_nn.sgd import SGD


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
    assert isinstance(make_optimizer(p, StageConfig(optimizer="sgd")), SGD)


def test_sgd_is_torchs_bit_for_bit_and_resumes():
    # the paper's rule: torch.optim.SGD's CPU path (p.add_(grad, alpha=-lr)), on a
    # non-convex problem where any rounding difference would grow
    def run(make, steps=60, split=None):
        g = torch.Generator().manual_seed(0)
        X = torch.randn(50, 4, generator=g, dtype=torch.float64)
        W = [(0.5 * torch.randn(5, 4, generator=g, dtype=torch.float64)).requires_grad_(),
             (0.5 * torch.randn(2, 5, generator=g, dtype=torch.float64)).requires_grad_()]
        opt = make(W)
        for k in range(steps):
            if split is not None and k == split:
                sd = opt.state_dict()
                opt = make(W)
                opt.load_state_dict(sd)
            opt.param_groups[0]["lr"] = 0.1 * (1 + k % 3)  # a schedule, as the trainers set it
            opt.zero_grad()
            (torch.tanh(X @ W[0].mT) @ W[1].mT).sin().sum().backward()
            opt.step()
        return W
    ours = run(lambda W: SGD(W, lr=0.1))
    theirs = run(lambda W: torch.optim.SGD(W, lr=0.1))
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))
    assert all(torch.equal(a, b) for a, b in zip(ours, run(lambda W: SGD(W, lr=0.1), split=23)))
