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
