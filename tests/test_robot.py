"""Unicycle kinematics (eq. 2-9): gradients, constraint, accessibility, conversions, batching."""
import math

import pytest
import torch

from mobile_nn.robot import (Unicycle, accessibility_matrix, body_to_wheels, nonholonomic_residual,
                             wheels_to_body)

F64 = torch.float64


def _rand(gen, *shape, lo=-1.0, hi=1.0):
    return lo + (hi - lo) * torch.rand(shape, generator=gen, dtype=F64)


def test_step_gradcheck_wrt_q_and_u_batched():
    robot = Unicycle(L=0.306, Ts=0.1)
    gen = torch.Generator().manual_seed(0)
    q = _rand(gen, 4, 5, 3, lo=-3, hi=3).requires_grad_(True)
    u = _rand(gen, 4, 5, 2).requires_grad_(True)
    assert torch.autograd.gradcheck(robot.step, (q, u), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_nonholonomic_constraint_holds_along_random_path():
    robot = Unicycle()
    gen = torch.Generator().manual_seed(1)
    u = _rand(gen, 3, 200, 2, lo=-0.5, hi=1.5)
    q0 = torch.tensor([0.75, -0.1, math.pi / 2], dtype=F64).expand(3, 3)
    q = robot.rollout(q0, u)
    assert q.shape == (3, 201, 3)
    assert (q[..., 2].max() - q[..., 2].min()) > 1.0  # the path really turns
    qdot = robot.derivative(q[..., :-1, :], u)
    res = nonholonomic_residual(q[..., :-1, :], qdot)
    assert res.abs().max() < 1e-12
    # the Euler step moves along the heading too: no sideways displacement
    dq = q[..., 1:, :] - q[..., :-1, :]
    assert nonholonomic_residual(q[..., :-1, :], dq).abs().max() < 1e-12
    # ... and the residual is not trivially zero: a pure sideways velocity gives 1
    th = q[..., 2]
    side = torch.stack((-torch.sin(th), torch.cos(th), torch.zeros_like(th)), -1)
    assert torch.allclose(nonholonomic_residual(q, side), torch.ones_like(th), atol=1e-12)


@pytest.mark.parametrize("L", [0.306, 0.1, 1.0, 2.5])
def test_accessibility_determinant_is_one_over_L_squared(L):
    theta = torch.linspace(-4 * math.pi, 4 * math.pi, 401, dtype=F64)
    A = accessibility_matrix(theta, L)
    assert A.shape == (401, 3, 3)
    det = torch.linalg.det(A)
    # eq. 9: det [f, g, [f, g]] = 1/L^2 (positive, independent of theta): full rank everywhere
    assert torch.allclose(det, torch.full_like(det, 1.0 / L ** 2), rtol=1e-12, atol=0)


def test_accessibility_columns_are_input_vector_fields():
    # columns 1-2 are the input vector fields of eq. 4 (jacobian_u / Ts)
    robot = Unicycle(L=0.4, Ts=0.05)
    theta = torch.linspace(-3, 3, 13, dtype=F64)
    A = accessibility_matrix(theta, robot.L)
    q = torch.stack((torch.zeros_like(theta), torch.zeros_like(theta), theta), -1)
    assert torch.allclose(A[..., :2], robot.jacobian_u(q) / robot.Ts, atol=1e-14)


def test_wheels_body_round_trip():
    gen = torch.Generator().manual_seed(2)
    u = _rand(gen, 7, 11, 2, lo=-2, hi=2)
    for L in (0.306, 0.05, 3.0):
        vw = wheels_to_body(u, L)
        assert torch.allclose(body_to_wheels(vw, L), u, atol=1e-13)
        assert torch.allclose(wheels_to_body(body_to_wheels(vw, L), L), vw, atol=1e-12)
    # eq. 2-3 by hand
    vw = wheels_to_body(torch.tensor([1.0, 0.4], dtype=F64), 0.3)
    assert torch.allclose(vw, torch.tensor([0.7, 2.0], dtype=F64), atol=1e-14)


@pytest.mark.parametrize("kwargs, key", [
    (dict(L=0), "robot.L"),
    (dict(L=-0.3), "robot.L"),
    (dict(L=float("nan")), "robot.L"),
    (dict(Ts=-1), "robot.Ts"),
    (dict(Ts=0.0), "robot.Ts"),
    (dict(Ts=float("inf")), "robot.Ts"),
])
def test_invalid_robot_raises_value_error_naming_key(kwargs, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        Unicycle(**kwargs)


def test_step_batched_equals_per_element():
    robot = Unicycle()
    gen = torch.Generator().manual_seed(3)
    q = _rand(gen, 4, 5, 3, lo=-3, hi=3)
    u = _rand(gen, 4, 5, 2)
    out = robot.step(q, u)
    assert out.shape == (4, 5, 3)
    for i in range(4):
        for j in range(5):
            assert torch.equal(out[i, j], robot.step(q[i, j], u[i, j]))
    # rollout over leading dims too
    useq = _rand(gen, 4, 6, 2)
    traj = robot.rollout(q[:, 0], useq)
    assert traj.shape == (4, 7, 3)
    for i in range(4):
        assert torch.equal(traj[i], robot.rollout(q[i, 0], useq[i]))


def test_jacobian_u_matches_autograd():
    robot = Unicycle(L=0.306, Ts=0.1)
    gen = torch.Generator().manual_seed(4)
    q = _rand(gen, 4, 5, 3, lo=-3, hi=3)
    u = _rand(gen, 4, 5, 2)
    J = robot.jacobian_u(q)
    assert J.shape == (4, 5, 3, 2)
    for i in range(4):
        for j in range(5):
            Ja = torch.autograd.functional.jacobian(lambda uu: robot.step(q[i, j], uu), u[i, j])
            assert torch.allclose(J[i, j], Ja, atol=1e-14)


def _step_loop(robot, q0, u):
    qs = [q0.expand(*u.shape[:-2], 3) if u.dim() > q0.dim() else q0]
    for k in range(u.shape[-2]):
        qs.append(robot.step(qs[-1], u[..., k, :]))
    return torch.stack(qs, dim=-2)


@pytest.mark.parametrize("seed", range(40))
def test_rollout_matches_the_step_loop(seed):
    """rollout integrates with cumulative sums, the loop's additions batched over time: the
    same poses to rounding (1e-12 relative to the largest coordinate, in float64)."""
    gen = torch.Generator().manual_seed(seed)
    robot = Unicycle(L=float(_rand(gen, 1, lo=0.05, hi=1.0)), Ts=float(_rand(gen, 1, lo=0.001, hi=0.5)))
    B, N = int(torch.randint(1, 200, (1,), generator=gen)), int(torch.randint(0, 300, (1,), generator=gen))
    q0 = _rand(gen, B, 3, lo=-5, hi=5)
    u = _rand(gen, B, N, 2, lo=-2, hi=2)

    def close(a, b):
        return a.shape == b.shape and bool(((a - b).abs() <= 1e-12 * (1 + b.abs().max())).all())
    assert close(robot.rollout(q0, u), _step_loop(robot, q0, u))
    # broadcast inputs, a single robot, extra leading dims
    assert close(robot.rollout(q0, u[0]), _step_loop(robot, q0, u[0].expand(B, N, 2)))
    assert close(robot.rollout(q0[0], u[0]), _step_loop(robot, q0[0], u[0]))
    q4, u4 = q0.reshape(B, 1, 3).expand(B, 2, 3), u.reshape(B, 1, N, 2).expand(B, 2, N, 2)
    assert close(robot.rollout(q4, u4), _step_loop(robot, q4, u4))


def test_rollout_is_differentiable_and_checks_shapes():
    robot = Unicycle()
    gen = torch.Generator().manual_seed(0)
    u = _rand(gen, 5, 40, 2)
    q0 = _rand(gen, 5, 3)
    qg, ug = q0.clone().requires_grad_(True), u.clone().requires_grad_(True)
    robot.rollout(qg, ug).sum().backward()
    assert qg.grad is not None and ug.grad is not None
    with pytest.raises(RuntimeError):
        robot.rollout(q0[0], u)  # q0 must already have the batch shape (as for the loop)


@pytest.mark.parametrize("seed", range(10))
def test_rollout_inside_is_the_filtered_rollout(seed):
    robot = Unicycle()
    gen = torch.Generator().manual_seed(seed)
    q0 = torch.tensor([0.75, -0.1, math.pi / 2], dtype=F64).expand(500, 3)
    u = _rand(gen, 500, 60, 2, lo=-0.4, hi=1.4)
    u[0, 5, 0] = float("nan")
    lo = torch.tensor([-0.25, -1.25, -4.85], dtype=F64)
    hi = torch.tensor([1.75, 1.25, 2.05], dtype=F64)
    ok, q = robot.rollout_inside(q0, u, lo, hi)
    full = _step_loop(robot, q0, u)
    want = ((full > lo) & (full < hi)).all(dim=-1).all(dim=-1)
    assert not want[0] and 0 < int(want.sum()) < 500
    assert torch.equal(ok, want)
    assert torch.allclose(q, full[want], rtol=0, atol=1e-12)
