"""Hybrid PRBS excitation: seeding, shapes, consistency with the plant, box, levels, holds."""
import math

import pytest
import torch

from mobile_nn.errors import ConfigError
from mobile_nn.robot import Unicycle
from mobile_nn.signals import HybridPRBS, prbs


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def test_generate_is_seeded(robot, excitation):
    a = excitation.generate(robot, _gen(7))
    b = excitation.generate(robot, _gen(7))
    c = excitation.generate(robot, _gen(8))
    assert torch.equal(a.u, b.u) and torch.equal(a.q, b.q) and a.trials == b.trials
    assert not torch.equal(a.u, c.u)
    assert not torch.equal(a.q, c.q)


@pytest.mark.parametrize("S, T", [(1, 10), (3, 25)])
def test_shapes(robot, S, T):
    exc = HybridPRBS(n_patterns=T, n_sequences=S, batch=1000)
    d = exc.generate(robot, _gen(0))
    assert d.u.shape == (S, T, 2)
    assert d.q.shape == (S, T + 1, 3)
    assert d.n_patterns == S * T
    # an explicit count overrides the configured one
    d2 = exc.generate(robot, _gen(0), n_sequences=S + 2)
    assert d2.u.shape == (S + 2, T, 2) and d2.q.shape == (S + 2, T + 1, 3)


def test_poses_are_the_plant_rollout_of_the_inputs(robot, excitation):
    d = excitation.generate(robot, _gen(3))
    q0 = torch.tensor(list(excitation.q0), dtype=torch.float64)
    assert torch.equal(d.q[:, 0], q0.expand(d.q.shape[0], 3))
    assert torch.allclose(d.q, robot.rollout(q0.expand(d.q.shape[0], 3), d.u), atol=1e-13, rtol=0)


def test_default_box_contains_every_pose():
    robot = Unicycle()
    exc = HybridPRBS(n_sequences=4, batch=4000)  # default box, 125 patterns
    d = exc.generate(robot, _gen(0))
    lo = torch.tensor(exc.box[0], dtype=torch.float64)
    hi = torch.tensor(exc.box[1], dtype=torch.float64)
    assert d.q.shape == (4, 126, 3)
    assert ((d.q > lo) & (d.q < hi)).all()
    assert d.trials >= 4


def test_unbounded_excitation_keeps_every_draw():
    robot = Unicycle()
    exc = HybridPRBS(n_patterns=50, n_sequences=3, box=None)
    d = exc.generate(robot, _gen(0))
    assert d.trials == 3
    assert d.u.shape == (3, 50, 2)


def test_levels_within_range_plus_small_amplitude(robot):
    exc = HybridPRBS(n_patterns=60, n_sequences=5, level_range=(-0.2, 0.9), small_amplitude=0.07,
                     box=None)
    d = exc.generate(robot, _gen(1))
    lo, hi = exc.level_range
    s = exc.small_amplitude
    assert d.u.min() >= lo - s - 1e-12
    assert d.u.max() <= hi + s + 1e-12
    assert exc.u_range == pytest.approx((lo - s, hi + s))
    # the fast PRBS is really there: u is not piecewise constant on the slow holds alone
    assert (d.u.diff(dim=1).abs() > 1e-9).float().mean() > 0.5


def _runs(row):
    """Lengths of runs of equal consecutive values."""
    change = torch.nonzero(row[1:] != row[:-1]).flatten() + 1
    edges = torch.cat((torch.tensor([0]), change, torch.tensor([row.numel()])))
    return edges.diff().tolist()


@pytest.mark.parametrize("hold", [(4, 12), (1, 3), (5, 5)])
def test_prbs_hold_lengths_within_bounds(hold):
    n = 300
    x = prbs(_gen(0), 16, n, -0.4, 1.4, hold, small=0.0)
    assert x.shape == (16, n)
    assert x.min() >= -0.4 and x.max() <= 1.4
    for row in x:
        runs = _runs(row)
        assert sum(runs) == n
        assert len(runs) >= n // hold[1]
        for r in runs[:-1]:
            assert hold[0] <= r <= hold[1], (runs, hold)
        assert 1 <= runs[-1] <= hold[1]  # the last run may be truncated


def test_prbs_small_component_is_plus_minus_small():
    n = 200
    base = prbs(_gen(5), 4, n, 0.0, 1.0, (4, 12), small=0.0)
    mixed = prbs(_gen(5), 4, n, 0.0, 1.0, (4, 12), small=0.05, small_hold=2)
    diff = mixed - base
    assert torch.allclose(diff.abs(), torch.full_like(diff, 0.05), atol=1e-12)
    # sign redrawn every small_hold = 2 samples
    sign = torch.sign(diff)
    assert torch.equal(sign[:, 0::2], sign[:, 1::2])
    assert (sign[:, 2::2] != sign[:, :-2:2]).any()  # ... and does change between pairs


@pytest.mark.parametrize("kw, key", [
    (dict(n_patterns=1), "n_patterns"),
    (dict(n_sequences=0), "n_sequences"),
    (dict(level_range=(1.4, -0.4)), "level_range"),
    (dict(level_range=(0.5, 0.5)), "level_range"),
    (dict(hold=(5, 3)), "hold"),
    (dict(hold=(0, 3)), "hold"),
    (dict(small_amplitude=-0.1), "small_amplitude"),
    (dict(q0=(5.0, 0.0, 0.0)), "q0"),
    (dict(q0=(0.75, -0.1, 3.0)), "q0"),
])
def test_invalid_config_raises(kw, key):
    with pytest.raises(ValueError, match=key):
        HybridPRBS(**kw)


def test_unreachable_box_gives_clear_error(robot):
    exc = HybridPRBS(n_patterns=60, level_range=(0.5, 1.4), batch=200, max_trials=400,
                     box=((0.7, -0.15, 1.5), (0.8, -0.05, 1.7)))
    with pytest.raises(ConfigError, match="excitation.box"):  # a config problem: one line at the entry points
        exc.generate(robot, _gen(0))


# ---- the straightforward implementation generate() and prbs() must reproduce bit for bit
def _prbs_reference(gen, batch, n, lo, hi, hold, small, small_hold=1, dtype=torch.float64):
    h0, h1 = int(hold[0]), int(hold[1])
    nseg = n // h0 + 1
    dur = torch.randint(h0, h1 + 1, (batch, nseg), generator=gen)
    ends = torch.cumsum(dur, dim=1)
    idx = torch.searchsorted(ends, torch.arange(n).expand(batch, n).contiguous(), right=True)
    amp = lo + (hi - lo) * torch.rand((batch, nseg), generator=gen, dtype=dtype)
    out = torch.gather(amp, 1, idx)
    if small > 0:
        nsmall = -(-n // small_hold)
        sign = 2.0 * torch.randint(0, 2, (batch, nsmall), generator=gen).to(dtype) - 1.0
        out = out + small * sign.repeat_interleave(small_hold, dim=1)[:, :n]
    return out


def _generate_reference(exc, robot, gen, n_sequences=None, dtype=torch.float64):
    want = int(exc.n_sequences if n_sequences is None else n_sequences)
    q0 = torch.tensor(list(exc.q0), dtype=dtype)
    kept_u, kept_q, trials, got = [], [], 0, 0
    while got < want:
        m = int(exc.batch) if exc.box is not None else want - got
        u = torch.stack([_prbs_reference(gen, m, exc.n_patterns, *exc.level_range, exc.hold, exc.small_amplitude,
                                         exc.small_hold, dtype) for _ in range(2)], dim=-1)
        q = robot.rollout(q0.expand(m, 3), u)
        trials += m
        if exc.box is not None:
            blo, bhi = (torch.tensor(list(b), dtype=dtype) for b in exc.box)
            ok = ((q > blo) & (q < bhi)).all(dim=-1).all(dim=-1)
            u, q = u[ok], q[ok]
        take = min(want - got, u.shape[0])
        kept_u.append(u[:take])
        kept_q.append(q[:take])
        got += take
    return torch.cat(kept_u), torch.cat(kept_q), trials


def _same(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and a.stride() == b.stride() and torch.equal(
        a.view(torch.int64 if a.dtype == torch.float64 else torch.int32),
        b.view(torch.int64 if b.dtype == torch.float64 else torch.int32))


@pytest.mark.parametrize("kw, dtype", [
    (dict(n_sequences=5, batch=3000), torch.float64),                     # the default box
    (dict(n_sequences=3, batch=2000, small_hold=3, hold=(2, 7)), torch.float64),
    (dict(n_sequences=2, n_patterns=40, batch=500, small_amplitude=0.0), torch.float64),
    (dict(n_sequences=4, box=None), torch.float64),
    (dict(n_sequences=2, batch=1500), torch.float32),
])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generate_matches_the_reference_implementation(kw, dtype, seed):
    exc = HybridPRBS(**kw)
    g_new, g_ref = _gen(seed), _gen(seed)
    d = exc.generate(Unicycle(), g_new, dtype=dtype)
    u, q, trials = _generate_reference(exc, Unicycle(), g_ref, dtype=dtype)
    assert _same(d.u, u) and _same(d.q, q) and d.trials == trials
    assert torch.equal(g_new.get_state(), g_ref.get_state())  # drew the same random numbers


@pytest.mark.parametrize("small_hold", [1, 4])
def test_prbs_matches_the_reference_implementation(small_hold):
    for dtype in (torch.float64, torch.float32):
        a = prbs(_gen(5), 300, 77, -0.4, 1.4, (3, 9), 0.05, small_hold, dtype)
        b = _prbs_reference(_gen(5), 300, 77, -0.4, 1.4, (3, 9), 0.05, small_hold, dtype)
        assert _same(a, b)


def test_default_size_generate_matches_the_reference_implementation():
    exc = HybridPRBS(n_sequences=20)  # conf/excitation/hybrid_prbs.yaml: 20 sequences, batches of 20000
    d = exc.generate(Unicycle(), _gen(0))
    u, q, trials = _generate_reference(exc, Unicycle(), _gen(0))
    assert _same(d.u, u) and _same(d.q, q) and d.trials == trials
    assert not d.u.is_inference() and not d.q.is_inference()  # usable as training data
