"""The stages' optimiser factories, the learning-rate schedule, the finiteness guard, and
an exact resume of the optimiser state (what the stage checkpoints rely on)."""
import functools
import math

import pytest
import torch

from mobile_nn.errors import Diverged
from mobile_nn.lm import LevenbergMarquardt
from mobile_nn.optim import StageConfig, check_finite, lr_at, make_optimizer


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


@pytest.mark.parametrize("make", [lambda p: torch.optim.Adam(p, lr=0.015), lambda p: torch.optim.SGD(p, lr=0.015)],
                         ids=["adam", "sgd"])
def test_optimizer_state_dict_resume_is_exact(make):
    for a, b in zip(_run(make), _run(make, split=77)):
        assert torch.equal(a, b)


def test_default_optimizer_is_torch_adam_at_the_stage_lr():
    p = [torch.zeros(3, requires_grad=True)]
    opt = make_optimizer(p, StageConfig(lr=0.02))
    assert isinstance(opt, torch.optim.Adam) and opt.param_groups[0]["lr"] == 0.02


@pytest.mark.parametrize("factory, cls", [
    (torch.optim.SGD, torch.optim.SGD),
    (functools.partial(torch.optim.Adam, betas=(0.8, 0.9)), torch.optim.Adam),  # what `_partial_: true` builds
    (LevenbergMarquardt, LevenbergMarquardt),
])
def test_make_optimizer_calls_the_factory(factory, cls):
    p = [torch.zeros(3, requires_grad=True)]
    opt = make_optimizer(p, StageConfig(lr=0.3, optimizer=factory))
    assert isinstance(opt, cls) and opt.param_groups[0]["lr"] == 0.3
    if cls is torch.optim.Adam:
        assert opt.param_groups[0]["betas"] == (0.8, 0.9)


@pytest.mark.parametrize("bad", ["adam", "sgd", None, 3])
def test_optimizer_must_be_a_factory(bad):
    with pytest.raises(ValueError, match="optimizer"):
        StageConfig(optimizer=bad)


def test_lr_schedule():
    const = StageConfig(epochs=10, lr=0.1)
    assert [lr_at(const, e) for e in range(10)] == [0.1] * 10
    cos = StageConfig(epochs=11, lr=0.1, schedule="cosine", lr_final=0.02)
    lrs = [lr_at(cos, e) for e in range(11)]
    assert lrs[0] == pytest.approx(0.1) and lrs[-1] == pytest.approx(0.002)
    assert lrs[5] == pytest.approx(0.1 * (0.02 + 0.98 * 0.5))
    assert all(b < a for a, b in zip(lrs, lrs[1:]))
    assert lr_at(StageConfig(epochs=1, lr=0.1, schedule="cosine"), 0) == 0.1


def test_check_finite_names_the_member():
    p = torch.zeros(2, requires_grad=True)
    p.grad = torch.zeros(2)
    check_finite(torch.tensor([1.0, 2.0]), [p], "sp", 3)  # finite: nothing happens
    with pytest.raises(Diverged, match=r"member 1") as ei:
        check_finite(torch.tensor([1.0, math.nan, 2.0]), [p], "sp", 3)
    assert ei.value.stage == "sp" and ei.value.step == 3
    with pytest.raises(Diverged, match="non-finite loss") as ei:
        check_finite(torch.tensor(math.inf), [p], "par", 0)
    assert "member" not in str(ei.value)  # a single run has no members to name
    p.grad = torch.tensor([0.0, math.inf])
    with pytest.raises(Diverged, match="gradient"):
        check_finite(torch.tensor(1.0), [p], "controller", 1)
