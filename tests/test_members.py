"""mobile_nn.members: one model, or a population stacked and run under torch.func.vmap.

A stacked population must compute, for every member, the numbers that member computes as
a plain single model. vmap batches the members' matrix products, which may round
differently in the last bits, so the comparisons are to 1e-12 relative to the largest
magnitude compared (float64; eps is 2.2e-16, a few rounding steps apart at most).
"""
from __future__ import annotations

import pytest
import torch

from mobile_nn.control import rollout
from mobile_nn.identification import _loss
from mobile_nn.members import Members, call
from mobile_nn.models import GRUPredictor, MLPController, ModifiedElman, NARXPredictor
from mobile_nn.trajectories import Lemniscate

F64 = torch.float64
REL = 1e-12  # float64, see the module docstring
P = 3  # members


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _close(a: torch.Tensor, b: torch.Tensor, rel: float = REL) -> bool:
    """The same shape and NaNs (NARX marks "no previous pose" by NaN), and elsewhere
    max |a - b| <= rel * max |b|."""
    assert a.shape == b.shape, (a.shape, b.shape)
    nan = torch.isnan(b)
    if not torch.equal(torch.isnan(a), nan):
        return False
    a, b = a[~nan], b[~nan]
    return float((a - b).abs().max()) <= rel * float(b.abs().max())


def _inputs(seed=9, S=2, T=12):
    g = _gen(seed)
    u = -0.4 + 1.8 * torch.rand((P, S, T, 2), generator=g, dtype=F64)
    q = torch.tensor([0.75, -0.1, 1.57], dtype=F64) + 0.3 * torch.randn((P, S, T + 1, 3), generator=g, dtype=F64)
    return u, q


PREDICTORS = {"elman": ModifiedElman, "gru": GRUPredictor, "narx": NARXPredictor}


@pytest.mark.parametrize("kind", list(PREDICTORS))
def test_stacked_predictors_compute_each_members_numbers(scaling, kind):
    models = [PREDICTORS[kind](scaling, generator=_gen(s)) for s in range(P)]
    pop = Members(models)
    assert pop.stacked and pop.n == P
    u, q = _inputs()
    sp_pred, sp_states = call(lambda p, u, q: p.record_states(u, q), [pop], u, q)
    par_pred, _ = call(lambda p, u, q0: p.record_states(u, None, q0=q0, parallel=True), [pop], u, q[..., 0, :])
    # an argument shared by every member (in_dims=None): the same inputs for all of them
    shared, _ = call(lambda p, u, q: p.record_states(u, q), [pop], u[0], q[0], in_dims=None)
    assert sp_pred.shape == par_pred.shape == shared.shape == (P, 2, 12, 3)
    for i, m in enumerate(models):
        with torch.no_grad():
            pred_i, states_i = m.record_states(u[i], q[i])
            assert _close(sp_pred[i], pred_i)
            assert len(sp_states) == len(states_i)
            assert all(_close(a[i], b) for a, b in zip(sp_states, states_i))
            assert _close(par_pred[i], m.record_states(u[i], None, q0=q[i, :, 0], parallel=True)[0])
            assert _close(shared[i], m.record_states(u[0], q[0])[0])
    # the members really differ (else the comparisons above check nothing)
    assert not torch.allclose(sp_pred[0], sp_pred[1])


def test_stacked_controllers_and_closed_loop_compute_each_members_numbers(scaling, robot):
    ctrls = [MLPController(scaling, generator=_gen(10 + s)) for s in range(P)]
    preds = [ModifiedElman(scaling, generator=_gen(20 + s)) for s in range(P)]
    C, Pm = Members(ctrls), Members(preds)
    z = torch.rand((P, 5, 8), generator=_gen(3), dtype=F64)
    out = call(lambda c, z: c(z), [C], z)
    ref = Lemniscate().reference(25, robot.Ts, lookahead=8)
    q0 = torch.tensor(Lemniscate().start_pose(), dtype=F64) + 0.05 * torch.randn(
        (P, 4, 3), generator=_gen(4), dtype=F64)  # 4 robots per member, each member its own starts

    def loop(c, p, q0):
        ro = rollout(c, robot, ref.q_ext, q0, ref.n_steps, predictor=p)
        return ro.q, ro.u, ro.q_m

    with torch.no_grad():
        q, u, q_m = call(loop, [C, Pm], q0, in_dims=0)
    assert q.shape == (P, 4, 26, 3) and u.shape == (P, 4, 25, 2) and q_m.shape == (P, 4, 25, 3)
    for i in range(P):
        with torch.no_grad():
            assert _close(out[i], ctrls[i](z[i]))
            ro = rollout(ctrls[i], robot, ref.q_ext, q0[i], ref.n_steps, predictor=preds[i])
        assert _close(q[i], ro.q) and _close(u[i], ro.u) and _close(q_m[i], ro.q_m)


def test_each_member_gets_its_own_gradient(scaling):
    models = [ModifiedElman(scaling, generator=_gen(s)) for s in range(P)]
    singles = [ModifiedElman(scaling, generator=_gen(s)) for s in range(P)]
    pop = Members(models)
    u, q = _inputs()
    with torch.no_grad():
        _, (q_in, *state) = call(lambda p, u, q: p.record_states(u, q), [pop], u, q)
    loss = call(_loss, [pop], u, q_in, tuple(state), q[..., 1:, :])
    assert loss.shape == (P,)
    loss.sum().backward()  # what the trainers do: the members share no weights
    for i, m in enumerate(singles):
        with torch.no_grad():
            _, (qi, *si) = m.record_states(u[i], q[i])
        li = _loss(m, u[i], qi, tuple(si), q[i, :, 1:])
        li.backward()
        assert _close(loss[i].detach(), li.detach())
        for name, p in m.named_parameters():
            assert _close(pop.params[name].grad[i], p.grad), name


def test_stacking_copies_every_members_tensors_exactly(scaling):
    models = [ModifiedElman(scaling, generator=_gen(s)) for s in range(P)]
    pop = Members(models)
    sd = pop.state_dict()
    assert set(sd) == set(models[0].state_dict())  # parameters and buffers (alpha, beta, scaling)
    for i, m in enumerate(models):
        mine = pop.member(i)
        assert mine is not m
        for k, v in m.state_dict().items():
            assert torch.equal(sd[k][i], v), k
            assert torch.equal(mine.state_dict()[k], v), k
    # the stacked tensors are the population's own: training them leaves the models alone
    with torch.no_grad():
        pop.params["VH"].add_(1.0)
    assert torch.equal(models[0].VH, ModifiedElman(scaling, generator=_gen(0)).VH)
    pop.load_state_dict(sd)
    assert all(torch.equal(pop.state_dict()[k], v) for k, v in sd.items())


def test_a_single_model_is_not_stacked(scaling):
    m = ModifiedElman(scaling, generator=_gen(0))
    one = Members([m])
    assert not one.stacked and one.n == 1 and one.module is m and one.member(0) is m
    assert [id(p) for p in one.parameters()] == [id(p) for p in m.parameters()]  # trained in place
    u, q = _inputs()
    pred, _ = call(lambda p, u, q: p.record_states(u, q), [one], u[0], q[0])
    with torch.no_grad():
        assert torch.equal(pred, m.record_states(u[0], q[0])[0])  # a plain call: the very same numbers
    assert one.per_member(torch.tensor(2.5)) == [2.5]
    with pytest.raises(ValueError, match="exactly one"):
        Members([m, ModifiedElman(scaling)], stacked=False)
    # a stacked population of one is a population (a member dimension in front)
    solo = Members([m], stacked=True)
    assert solo.stacked and solo.params["VH"].shape == (1,) + m.VH.shape


def test_per_member_bookkeeping(scaling):
    models = [MLPController(scaling, generator=_gen(s)) for s in range(P)]
    pop = Members(models)
    assert pop.per_member(torch.tensor([1.0, 2.0, 3.0])) == [1.0, 2.0, 3.0]
    assert pop.mean(torch.arange(12, dtype=F64).reshape(P, 4)) == [1.5, 5.5, 9.5]
    snap = pop.state_dict()
    with torch.no_grad():
        for p in pop.parameters():
            p.mul_(2.0)
    # keep-best per member: members 0 and 2 improved (take the current weights), 1 did not
    kept = pop.take(snap, torch.tensor([True, False, True]))
    now = pop.state_dict()
    for k in snap:
        assert torch.equal(kept[k][0], now[k][0]) and torch.equal(kept[k][2], now[k][2])
        assert torch.equal(kept[k][1], snap[k][1])
    pop.freeze()
    assert pop.trainable() == [] and len(pop.parameters()) == 4
    assert pop.metadata()["kind"] == "mlp"
