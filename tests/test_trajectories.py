"""Reference trajectories: eq. 50-52, exact reachability, unwrapping, the registry."""
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from mobile_nn import trajectories
from mobile_nn.robot import Unicycle, body_to_wheels
from mobile_nn.trajectories import Lemniscate, Trajectory


@dataclass(frozen=True)
class _Circle(Trajectory):
    """A test-only (unregistered) curve whose heading winds through many multiples of pi."""

    radius: float = 1.0

    def position(self, t):
        w = 2.0 * math.pi / self.period
        return self.radius * np.cos(w * t), self.radius * np.sin(w * t)


@pytest.mark.parametrize("kw", [dict(), dict(period=8.0, amplitude_x=0.5, amplitude_y=1.5, centre=(-0.2, 0.3))])
def test_lemniscate_matches_eq_50_51(kw):
    traj = Lemniscate(**kw)
    Ts, N = 0.1, 137
    ref = traj.reference(N, Ts)
    T = kw.get("period", 10.0)
    ax, ay = kw.get("amplitude_x", 0.75), kw.get("amplitude_y", 1.0)
    cx, cy = kw.get("centre", (0.75, 0.0))
    t = torch.arange(N + 1, dtype=torch.float64) * Ts
    assert torch.allclose(ref.t, t, atol=1e-14)
    assert ref.q.shape == (N + 1, 3)
    assert torch.allclose(ref.q[:, 0], cx + ax * torch.sin(2 * math.pi * t / T), atol=1e-12)
    assert torch.allclose(ref.q[:, 1], cy + ay * torch.sin(4 * math.pi * t / T), atol=1e-12)
    assert ref.period_steps == round(T / Ts)


def _feedforward_rollout(ref, robot):
    N = ref.n_steps
    vw = torch.stack((ref.v[:N], ref.omega[:N]), dim=-1)
    u = body_to_wheels(vw, robot.L)
    return robot.rollout(ref.q[0], u)


@pytest.mark.parametrize("Ts", [0.1, 0.05])
def test_forward_difference_reference_is_exactly_reachable(Ts):
    robot = Unicycle(L=0.306, Ts=Ts)
    ref = Lemniscate(difference="forward").reference(int(round(20 / Ts)), Ts)
    q = _feedforward_rollout(ref, robot)
    assert q.shape == ref.q.shape
    assert (q - ref.q).abs().max() < 1e-9


def test_backward_difference_reference_is_not_exactly_reachable():
    robot = Unicycle(L=0.306, Ts=0.1)
    ref = Lemniscate(difference="backward").reference(100, 0.1)
    q = _feedforward_rollout(ref, robot)
    assert (q - ref.q).abs().max() > 1e-3


def test_backward_lags_forward_by_one_sample():
    fwd = Lemniscate(difference="forward").reference(50, 0.1)
    bwd = Lemniscate(difference="backward").reference(50, 0.1)
    assert torch.equal(fwd.q[:, :2], bwd.q[:, :2])
    assert torch.allclose(bwd.q[1:, 2], fwd.q[:-1, 2], atol=1e-12)


@pytest.mark.parametrize("traj", [Lemniscate(), Lemniscate(difference="backward"), _Circle(period=4.0)],
                         ids=["lemniscate", "lemniscate-backward", "circle"])
def test_heading_is_unwrapped(traj):
    ref = traj.reference(300, 0.1)  # several laps
    th = ref.q_ext[:, 2]
    assert th.diff().abs().max() < math.pi
    # it really leaves (-pi, pi], so a wrapped heading would have failed the check above
    assert th.abs().max() > math.pi + 0.5


def test_circle_heading_is_tangent():
    ref = _Circle(period=4.0).reference(40, 0.1)
    th = ref.q[:, 2]
    # forward chord heading: strictly increasing by 2 pi Ts / period each sample
    assert torch.allclose(th.diff(), torch.full_like(th[1:], 2 * math.pi * 0.1 / 4.0), atol=1e-12)


def test_default_start_pose():
    assert Lemniscate().start_pose() == pytest.approx([0.75, -0.1, math.pi / 2], abs=1e-15)
    assert trajectories.get("lemniscate").start_pose() == pytest.approx([0.75, -0.1, math.pi / 2], abs=1e-15)
    # without q0, the start pose is the reference's first pose
    free = Lemniscate(q0=None)
    assert free.start_pose() == pytest.approx(free.reference(5, 0.1).q[0].tolist(), abs=1e-12)


def test_registry_get_and_unknown_name():
    assert "lemniscate" in trajectories.names()
    assert isinstance(trajectories.get("lemniscate", period=5.0), Lemniscate)
    with pytest.raises(ValueError) as ei:
        trajectories.get("nope")
    msg = str(ei.value)
    assert "nope" in msg
    for name in trajectories.names():
        assert name in msg


@pytest.mark.parametrize("kw", [dict(period=0.0), dict(period=float("nan")), dict(difference="central"),
                                dict(q0=(0.0, 1.0))])
def test_invalid_trajectory_raises(kw):
    with pytest.raises(ValueError, match="trajectory"):
        Lemniscate(**kw)
