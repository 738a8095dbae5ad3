"""BatchedLBFGS: torch.optim.LBFGS's algorithm, members independent of each other and of P."""
import pytest
import torch

from mobile_nn.lbfgs import BatchedLBFGS


def _problem(seed):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(200, 5, generator=g, dtype=torch.float64)
    Y = torch.sin(X.sum(1, keepdim=True)).repeat(1, 3)
    W = [0.5 * torch.randn(6, 5, generator=g, dtype=torch.float64),
         0.5 * torch.randn(3, 6, generator=g, dtype=torch.float64)]
    return X, Y, W


def _loss(X, Y, W):
    return 0.5 * ((torch.tanh(X @ W[0].mT) @ W[1].mT - Y) ** 2).sum(-1).mean(-1)


def _single(seed, steps, opt_cls=BatchedLBFGS, **kw):
    X, Y, W0 = _problem(seed)
    W = [w.clone().requires_grad_() for w in W0]
    opt = opt_cls(W, lr=1.0, max_iter=20, history_size=20, **kw)
    losses = []

    def closure():
        opt.zero_grad()
        loss = _loss(X, Y, W)
        loss.backward()
        return loss
    for _ in range(steps):
        losses.append(float(opt.step(closure).detach()))
    return W, losses


def test_matches_torch_lbfgs_until_rounding_grows():
    # same algorithm: the same iterates up to rounding (dots are row sums here, BLAS dots
    # in torch) for the first steps, before a non-convex problem amplifies the difference
    W, ours = _single(0, 3)
    Wt, theirs = _single(0, 3, torch.optim.LBFGS, line_search_fn="strong_wolfe")
    assert ours == pytest.approx(theirs, rel=1e-10)
    for a, b in zip(W, Wt):
        assert torch.allclose(a, b, rtol=0, atol=1e-9)


def test_decreases_loss():
    _, losses = _single(1, 10)
    assert losses[-1] < 0.1 * losses[0]


@pytest.mark.parametrize("P", [1, 4])
def test_members_bitwise_equal_single_runs(P):
    data = [_problem(s) for s in range(P)]
    X = torch.stack([d[0] for d in data])
    Y = torch.stack([d[1] for d in data])
    W = [torch.stack([d[2][k] for d in data]).requires_grad_() for k in range(2)]
    opt = BatchedLBFGS(W, lr=1.0, max_iter=20, history_size=20, batched=True)

    def closure():
        opt.zero_grad()
        loss = _loss(X, Y, W)
        loss.sum().backward()
        return loss
    for _ in range(6):
        assert opt.step(closure).shape == (P,)
    for s in range(P):
        Ws, _ = _single(s, 6)
        for k in range(2):
            assert torch.equal(W[k][s], Ws[k].detach()), (s, k)


def test_state_dict_resume_is_exact():
    X, Y, W0 = _problem(2)

    def run(split):
        W = [w.clone().requires_grad_() for w in W0]
        opt = BatchedLBFGS(W)

        def closure():
            opt.zero_grad()
            loss = _loss(X, Y, W)
            loss.backward()
            return loss
        for i in range(4):
            if i == split:
                sd = opt.state_dict()
                opt = BatchedLBFGS(W)
                opt.load_state_dict(sd)
            opt.step(closure)
        return W
    for a, b in zip(run(-1), run(2)):
        assert torch.equal(a, b)


def test_rejects_mismatched_member_dims():
    with pytest.raises(ValueError, match="leading member dimension"):
        BatchedLBFGS([torch.zeros(3, 2), torch.zeros(4, 2)], batched=True)


# ---------------------------------------------------------------- scripted single-problem step
def _sp_problem(dtype, seed=0):
    from mobile_nn.models import ModifiedElman
    from mobile_nn.robot import Unicycle
    from mobile_nn.scaling import Scaling
    from mobile_nn.signals import HybridPRBS

    robot = Unicycle(L=0.306, Ts=0.1)
    exc = HybridPRBS(n_patterns=60, n_sequences=4)
    data = exc.generate(robot, torch.Generator().manual_seed(seed), dtype=dtype)
    scaling = Scaling.from_design(exc.u_range, exc.box, robot.Ts, robot.L, q_data=data.q)
    return ModifiedElman(scaling, generator=torch.Generator().manual_seed(seed), dtype=dtype), data


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_scripted_step_is_the_closure_step_bit_for_bit(dtype):
    # the scripted step mirrors BatchedLBFGS.step op for op: after epochs that fill the
    # history (20 pairs), restart line searches and stop early, every iterate, the state and
    # the losses are equal, not close
    import copy

    pa, data = _sp_problem(dtype)
    pb = copy.deepcopy(pa)
    oa = BatchedLBFGS(list(pa.parameters()), lr=1.0, max_iter=20, history_size=20)
    ob = BatchedLBFGS(list(pb.parameters()), lr=1.0, max_iter=20, history_size=20)
    q_t = data.q[..., 1:, :]
    for _ in range(6):
        preps = []
        for p in (pa, pb):
            _, (q_in, *state) = p.record_states(data.u, data.q, q0=data.q[..., 0, :])
            preps.append(p.loss_inputs(data.u, q_in, tuple(state), q_t))
        fa = oa.step_objective(pa.objective_from(preps[0]))

        def closure():
            ob.zero_grad()
            loss, grads = pb.loss_and_grad_from(preps[1])
            for p, g in zip(pb.parameters(), grads):
                p.grad = g
            return loss
        fb = ob.step(closure)
        assert torch.equal(fa, fb)
        assert all(torch.equal(a, b) for a, b in zip(pa.parameters(), pb.parameters()))
        assert all(torch.equal(oa.state[k], ob.state[k]) for k in ob.state)
    assert int(oa.state["func_evals"]) > 6 * 20  # line searches took extra evaluations
    assert int((oa.state["ro"] != 0).sum()) == 20


def test_scripted_step_stops_at_a_non_finite_loss():
    pa, data = _sp_problem(torch.float64)
    _, (q_in, *state) = pa.record_states(data.u, data.q, q0=data.q[..., 0, :])
    q_t = data.q[..., 1:, :].clone()
    q_t[0, 3, 0] = float("nan")
    opt = BatchedLBFGS(list(pa.parameters()))
    with pytest.raises(FloatingPointError, match="non-finite loss nan"):
        opt.step_objective(pa.objective_from(pa.loss_inputs(data.u, q_in, tuple(state), q_t)))
    with pytest.raises(ValueError, match="one problem"):
        BatchedLBFGS([torch.zeros(2, 3)], batched=True).step_objective(None)


def test_cubic_interpolation_is_torchs_with_a_midpoint_for_degenerate_cubics():
    from torch.optim.lbfgs import _cubic_interpolate as theirs

    from mobile_nn.lbfgs import _cubic_interpolate
    from mobile_nn.models.base import script

    ours = script(_cubic_interpolate)  # as the line search (a TorchScript class) runs it
    g = torch.Generator().manual_seed(0)
    for _ in range(300):
        x1, f1, g1, x2, f2, g2 = (torch.randn(6, generator=g, dtype=torch.float64) * 3).tolist()
        lo, hi = (x1, x2) if x1 <= x2 else (x2, x1)
        want = theirs(*(torch.tensor(v, dtype=torch.float64) for v in (x1, f1, g1, x2, f2, g2)))
        assert ours(x1, f1, g1, x2, f2, g2, lo, hi) == pytest.approx(float(want), rel=1e-12, abs=1e-12)
        assert lo - 1.0 <= ours(x1, f1, g1, x2, f2, g2, lo - 1.0, lo - 0.5) <= lo - 0.5  # within the bounds
    # coincident points, a zero denominator, d1 ** 2 overflowing: the midpoint of the bounds
    for args in [(1.0, 1.0, -1.0, 1.0, 0.5, 0.2), (0.0, 0.0, 1e200, 1.0, 0.0, 1e200),
                 (0.0, 1.0, 0.0, 1.0, 1.0, 0.0), (0.0, 0.0, float("inf"), 1.0, 0.0, 1.0)]:
        assert ours(*args, -2.0, 4.0) == 1.0
        assert _cubic_interpolate(*args, -2.0, 4.0) == 1.0  # the population's search runs it as Python
