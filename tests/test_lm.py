"""mobile_nn.lm.LevenbergMarquardt: damped Gauss-Newton steps, one problem per member."""
from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from mobile_nn.lm import LevenbergMarquardt
from mobile_nn.members import Members
from mobile_nn.optim import StageConfig, is_residual_optimizer, make_optimizer

F64 = torch.float64


class Exp(nn.Module):
    """y = a exp(b x): a small non-linear least-squares problem."""

    def __init__(self, a=1.0, b=0.0):
        super().__init__()
        self.a = nn.Parameter(torch.tensor(a, dtype=F64))
        self.b = nn.Parameter(torch.tensor(b, dtype=F64))

    def forward(self, x):
        return self.a * torch.exp(self.b * x)


def residual(model, x, y):
    """One sample's residual (x, y each (1,))."""
    return model(x) - y


def _data(a, b, n=40):
    x = torch.linspace(0.0, 2.0, n, dtype=F64)[:, None]
    return x, a * torch.exp(b * x)


def _loss(model, x, y):
    with torch.no_grad():
        return float(0.5 * ((model(x) - y) ** 2).sum(-1).mean())


def _run(model, x, y, steps, **kw):
    m = Members([model])
    opt = LevenbergMarquardt(m.parameters(), **kw)
    losses, lams = [], []
    for _ in range(steps):
        losses.append(float(opt.step(m, residual, x, y)))
        lams.append(float(opt.lam))
    return losses, lams


def test_decreases_a_least_squares_loss_to_the_exact_fit():
    x, y = _data(2.0, -1.5)
    model = Exp(1.0, 0.0)
    start = _loss(model, x, y)
    losses, _ = _run(model, x, y, 25)
    # the loss it returns is the loss after the step, never above the one before
    assert losses[-1] == pytest.approx(_loss(model, x, y), rel=1e-12, abs=1e-30)
    assert all(b <= a for a, b in zip([start] + losses, losses))
    assert losses[-1] < 1e-20 * start  # noise-free data: it converges to the exact parameters
    assert float(model.a.detach()) == pytest.approx(2.0, rel=1e-9)
    assert float(model.b.detach()) == pytest.approx(-1.5, rel=1e-9)


def test_rejects_a_step_that_would_raise_the_loss():
    # a linear problem, whose Gauss-Newton step lands on the minimum: three times that step
    # (lr=3) overshoots to a residual -2 r, four times the loss, and must be refused
    class Line(nn.Module):
        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.tensor([0.3, -0.2], dtype=F64))

        def forward(self, x):
            return self.w[0] + self.w[1] * x

    x = torch.linspace(-1, 1, 20, dtype=F64)[:, None]
    y = 1.0 + 2.0 * x
    model = Line()
    m = Members([model])
    before = model.w.detach().clone()
    f0 = _loss(model, x, y)
    opt = LevenbergMarquardt(m.parameters(), lr=3.0, damping=1e-9, damping_min=1e-12)
    loss = opt.step(m, residual, x, y)
    assert torch.equal(model.w.detach(), before)  # not moved at all
    assert float(loss) == pytest.approx(f0, rel=1e-12)  # the loss it reports is the kept one
    assert float(opt.lam) == pytest.approx(1e-9 * 10.0, rel=1e-12)  # damping grew by `increase`
    # the same step at lr=1 is accepted and the damping shrinks by `decrease`; damped by
    # lam = 1e-8 it leaves ~lam of the residual, ~lam^2 = 1e-16 of the loss
    opt.param_groups[0]["lr"] = 1.0
    assert float(opt.step(m, residual, x, y)) < 1e-14 * f0
    assert float(opt.lam) == pytest.approx(1e-8 * 0.3, rel=1e-12)


def test_a_non_finite_trial_is_never_accepted():
    # r = log(a) - log(target): from a = 1 the Gauss-Newton step goes to a < 0, log -> NaN
    class Log(nn.Module):
        def __init__(self):
            super().__init__()
            self.a = nn.Parameter(torch.tensor([1.0], dtype=F64))

    def r(model, t):
        return torch.log(model.a) - t

    model = Log()
    m = Members([model])
    opt = LevenbergMarquardt(m.parameters(), damping=0.01)
    loss = opt.step(m, r, torch.full((1, 1), -5.0, dtype=F64))
    assert float(model.a.detach()) == 1.0 and float(loss) == pytest.approx(12.5) and float(opt.lam) == pytest.approx(0.1)
    for _ in range(40):  # more damping, shorter steps: it gets there without ever leaving a > 0
        loss = opt.step(m, r, torch.full((1, 1), -5.0, dtype=F64))
        assert float(model.a.detach()) > 0 and math.isfinite(float(loss))
    assert float(model.a.detach()) == pytest.approx(math.exp(-5.0), rel=1e-9)


def test_each_member_has_its_own_damping_and_its_own_iterates():
    # three problems; member 1 starts at its exact solution, so every step it tries is
    # refused (no decrease) and only its damping grows, while the others' shrink
    problems = [((2.0, -1.5), (1.0, 0.0)), ((0.5, 0.8), (0.5, 0.8)), ((-1.0, 0.3), (-0.5, 1.0))]
    data = [_data(*truth) for truth, _ in problems]
    x = torch.stack([d[0] for d in data])
    y = torch.stack([d[1] for d in data])
    pop = Members([Exp(*start) for _, start in problems])
    opt = LevenbergMarquardt(pop.parameters(), damping=0.01)
    lams, losses = [], []
    for _ in range(8):
        losses.append(opt.step(pop, residual, x, y))
        lams.append(opt.lam.clone())
        assert losses[-1].shape == (3,) and opt.lam.shape == (3,)
    assert [float(v) for v in lams[-1][1:2]] == pytest.approx([min(0.01 * 10 ** 8, 1e9)], rel=1e-12)
    assert float(lams[-1][0]) < 0.01 and float(lams[-1][2]) < 0.01
    assert torch.equal(pop.params["a"][1], torch.tensor(0.5, dtype=F64))  # never moved
    # each member is the single run of its own problem: the same losses and damping at every
    # step, to 1e-12 relative (vmap batches the solves; the rounding may differ in the last bits)
    for i, ((_, start), (xi, yi)) in enumerate(zip(problems, data)):
        model = Exp(*start)
        single_losses, single_lams = _run(model, xi, yi, 8, damping=0.01)
        assert [float(v[i]) for v in losses] == pytest.approx(single_losses, rel=1e-12, abs=1e-300)
        assert [float(v[i]) for v in lams] == pytest.approx(single_lams, rel=1e-12)
        assert float(pop.params["a"][i].detach()) == pytest.approx(float(model.a.detach()), rel=1e-12)
        assert float(pop.params["b"][i].detach()) == pytest.approx(float(model.b.detach()), rel=1e-12, abs=1e-300)


def test_the_damping_stays_within_its_bounds():
    x, y = _data(0.5, 0.8)
    _, lams = _run(Exp(0.5, 0.8), x, y, 5, damping=1.0, damping_max=100.0)  # always refused
    assert lams == pytest.approx([10.0, 100.0, 100.0, 100.0, 100.0])
    x, y = _data(2.0, -1.5)
    _, lams = _run(Exp(1.0, 0.0), x, y, 30, damping=1e-3, damping_min=1e-6)
    assert min(lams) == pytest.approx(1e-6)


def test_state_dict_resumes_the_damping_and_lr():
    x, y = _data(2.0, -1.5)
    a, b = Exp(1.0, 0.0), Exp(1.0, 0.0)
    ma, mb = Members([a]), Members([b])
    oa = LevenbergMarquardt(ma.parameters(), damping=0.05)
    ob = LevenbergMarquardt(mb.parameters(), damping=0.05)
    for _ in range(3):
        oa.step(ma, residual, x, y)
        ob.step(mb, residual, x, y)
    oa.param_groups[0]["lr"] = 0.5
    ob.param_groups[0]["lr"] = 0.5
    resumed = LevenbergMarquardt(mb.parameters(), damping=0.05)
    resumed.load_state_dict(ob.state_dict())
    for _ in range(3):
        oa.step(ma, residual, x, y)
        resumed.step(mb, residual, x, y)
    assert torch.equal(a.a, b.a) and torch.equal(a.b, b.b) and torch.equal(oa.lam, resumed.lam)


@pytest.mark.parametrize("kw", [dict(lr=0.0), dict(lr=-1.0), dict(damping=0.0), dict(damping=math.nan),
                                dict(increase=0.5), dict(decrease=1.5), dict(damping=10.0, damping_max=1.0),
                                dict(lr=True)])
def test_invalid_settings_raise(kw):
    with pytest.raises(ValueError):
        LevenbergMarquardt([torch.zeros(1, requires_grad=True)], **kw)


def test_is_a_stage_optimizer_factory():
    p = Members([Exp()]).parameters()
    opt = make_optimizer(p, StageConfig(lr=0.7, optimizer=LevenbergMarquardt))
    assert isinstance(opt, LevenbergMarquardt) and opt.param_groups[0]["lr"] == 0.7
    assert is_residual_optimizer(opt) and not is_residual_optimizer(torch.optim.Adam(p))


def test_forward_and_reverse_mode_take_the_same_steps():
    """A sample with as many residuals as parameters or more gets forward mode; either mode
    gives the same Jacobian, the residuals beside it, and so the same iterates."""
    x, y = _data(2.0, -1.5)

    def thrice(model, x, y):  # 3 residuals a sample, 2 parameters
        d = model(x) - y
        return torch.cat((d, d, d), -1)

    runs = {}
    for reverse in (None, True, False):
        m = Members([Exp(1.0, 0.0)])
        opt = LevenbergMarquardt(m.parameters())
        opt.reverse = reverse
        runs[reverse] = [float(opt.step(m, thrice, x, y)) for _ in range(8)]
        if reverse is None:
            assert opt.reverse is False  # chosen at the first step
    assert runs[None] == runs[False]
    assert runs[True] == pytest.approx(runs[False], rel=1e-12)
    assert runs[False][-1] < 1e-6 * runs[False][0]
    m = Members([Exp(1.0, 0.0)])
    opt = LevenbergMarquardt(m.parameters())
    opt.step(m, residual, x, y)
    assert opt.reverse is True  # one residual a sample
