"""fast_closed_loop (the rearranged, scripted many-robot loop) against the plain modules."""
import math

import pytest
import torch

from mobile_nn.control import closed_loop, fast_closed_loop
from mobile_nn.models.elman import ModifiedElman
from mobile_nn.models.mlp import MLPController
from mobile_nn.robot import Unicycle
from mobile_nn.scaling import Scaling
from mobile_nn.trajectories import Lemniscate


def _parts(hidden_c=11, hidden_p=6, robots=7, steps=30, seed=1):
    robot = Unicycle()
    sc = Scaling.from_design((-0.4, 1.4), [[-0.25, -1.25, -4.85], [1.75, 1.25, 2.05]], robot.Ts, robot.L)
    ctrl = MLPController(sc, hidden=hidden_c, generator=torch.Generator().manual_seed(seed))
    pred = ModifiedElman(sc, hidden=hidden_p, generator=torch.Generator().manual_seed(seed + 1))
    traj = Lemniscate()
    ref = traj.reference(steps, robot.Ts, lookahead=8)
    g = torch.Generator().manual_seed(seed + 2)
    q0 = torch.tensor(traj.start_pose(), dtype=torch.float64) + 0.1 * torch.randn(robots, 3, generator=g,
                                                                                 dtype=torch.float64)
    # headings a turn away exercise the heading wrap
    q0[:, 2] += 2 * math.pi * (torch.arange(robots, dtype=torch.float64) % 3 - 1)
    return robot, ctrl, pred, ref, q0


def _reference(ctrl, pred, robot, ref, q0, n=None):
    ro = closed_loop(ctrl, robot, ref, q0, n)
    qm, _ = pred.record_states(ro.u, ro.q)
    return ro.q, ro.u, qm


@pytest.mark.parametrize("hidden", [(11, 6), (3, 2), (1, 1)])
def test_fast_closed_loop_float64_matches_modules(hidden):
    robot, ctrl, pred, ref, q0 = _parts(*hidden)
    want = _reference(ctrl, pred, robot, ref, q0)
    got = fast_closed_loop(ctrl, pred, robot, ref, q0, dtype=torch.float64)
    for g, w in zip(got, want):
        assert g.shape == w.shape and g.dtype == torch.float64
        assert torch.allclose(g, w, rtol=0, atol=1e-10), float((g - w).abs().max())


def test_fast_closed_loop_float32_agrees_to_float32_rounding():
    robot, ctrl, pred, ref, q0 = _parts(robots=64, steps=30)
    want = _reference(ctrl, pred, robot, ref, q0)
    got = fast_closed_loop(ctrl, pred, robot, ref, q0)
    for g, w in zip(got, want):
        assert g.dtype == torch.float32
        assert float((g.double() - w).abs().max()) < 2e-4  # the untrained closed loop amplifies rounding
    # step by step, from the fast loop's own states, the float64 modules agree to float32 rounding
    q, u, qm = (t.double() for t in got)
    qe = ref.q_ext
    state = pred.initial_state(q0.shape[:-1])
    u_prev = torch.zeros_like(u[:, 0])
    with torch.no_grad():
        for k in range(ref.n_steps):
            uk = ctrl(ctrl.features(q[:, k], qe[k + 1], qe[k + 2], u_prev))
            qmk, state = pred.step(u[:, k], q[:, k], state)
            assert float((uk - u[:, k]).abs().max()) < 1e-5
            assert float((qmk - qm[:, k]).abs().max()) < 1e-5
            assert float((robot.step(q[:, k], u[:, k]) - q[:, k + 1]).abs().max()) < 1e-5
            u_prev = u[:, k]


def test_fast_closed_loop_n_steps_and_no_predictor():
    robot, ctrl, pred, ref, q0 = _parts(steps=30)
    q, u, qm = fast_closed_loop(ctrl, pred, robot, ref, q0, n_steps=12, dtype=torch.float64)
    wq, wu, wqm = _reference(ctrl, pred, robot, ref, q0, 12)
    assert q.shape == (7, 13, 3) and u.shape == (7, 12, 2) and qm.shape == (7, 12, 3)
    assert torch.allclose(q, wq, atol=1e-10) and torch.allclose(u, wu, atol=1e-10)
    assert torch.allclose(qm, wqm, atol=1e-10)
    # without a predictor the control is the same and q_m is the measured pose
    q0_, u0_, qm0 = fast_closed_loop(ctrl, None, robot, ref, q0, n_steps=12, dtype=torch.float64)
    assert torch.allclose(q0_, q, atol=1e-12) and torch.allclose(u0_, u, atol=1e-12)
    assert torch.equal(qm0, q0_[:, :-1])


def test_fast_closed_loop_calls_are_independent():
    robot, ctrl, pred, ref, q0 = _parts()
    a = fast_closed_loop(ctrl, pred, robot, ref, q0)
    b = fast_closed_loop(ctrl, pred, robot, ref, q0 + 0.01)
    c = fast_closed_loop(ctrl, pred, robot, ref, q0)
    for x, y, z in zip(a, b, c):
        assert torch.equal(x, z) and not torch.equal(x, y)


def test_fast_closed_loop_rejects_what_it_cannot_run():
    robot, ctrl, pred, ref, q0 = _parts()
    with pytest.raises(ValueError):
        fast_closed_loop(MLPController(ctrl.scaling, activation="tanh"), pred, robot, ref, q0)
    with pytest.raises(ValueError):
        fast_closed_loop(ctrl, ModifiedElman(pred.scaling, target="absolute"), robot, ref, q0)
