"""Differential-drive (unicycle) kinematics of the paper, eq. 2-9.

Poses are ``q = (x, y, theta)`` in the last dimension and wheel speeds are
``u = (V_R, V_L)``; every function broadcasts over leading dimensions, so a batch of
robots (or a population of seeds) is just a shape."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .checks import number
from .layout import stack_features

__all__ = ["Unicycle", "wheels_to_body", "body_to_wheels", "chord_speeds", "accessibility_matrix",
           "nonholonomic_residual", "wrap_angle", "robot_frame_error"]


def wheels_to_body(u: torch.Tensor, L: float) -> torch.Tensor:
    """Eq. 2-3: wheel speeds (..., 2) -> (linear v, angular omega) (..., 2)."""
    vr, vl = u[..., 0], u[..., 1]
    return stack_features(((vr + vl) / 2.0, (vr - vl) / L))


def body_to_wheels(vw: torch.Tensor, L: float) -> torch.Tensor:
    """Inverse of eq. 2-3: (v, omega) (..., 2) -> (V_R, V_L) (..., 2)."""
    v, w = vw[..., 0], vw[..., 1]
    return stack_features((v + 0.5 * L * w, v - 0.5 * L * w))


def chord_speeds(q: torch.Tensor, Ts: float) -> torch.Tensor:
    """(v, omega) (..., M-1, 2) along the chords of poses q (..., M, 3) (unwrapped headings)."""
    dq = q.diff(dim=-2)
    return torch.stack((dq[..., 0].hypot(dq[..., 1]), dq[..., 2]), dim=-1) / Ts


TWO_PI = 2.0 * math.pi


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap to [-pi, pi]: a - 2 pi round(a / 2 pi), gradient 1 almost everywhere.

    Plain arithmetic rather than atan2(sin a, cos a): torch's vectorised and scalar atan2
    round differently, so the result would depend on where an element sits in its
    tensor, and a population member (one slice of a stacked tensor) would drift from the
    single run with its seed."""
    return a - TWO_PI * torch.round(a / TWO_PI)


def robot_frame_error(q_ref: torch.Tensor, q: torch.Tensor, wrap: bool = True) -> torch.Tensor:
    """Eq. 37: the error q_ref - q rotated into the body frame of pose ``q``.

    The rotation is orthogonal, so the squared norm of the position part equals the
    world-frame one; the body frame is what makes a controller input invariant to where
    the robot is and which way it faces."""
    dx, dy, dth = (q_ref - q).unbind(-1)
    c, s = torch.cos(q[..., 2]), torch.sin(q[..., 2])
    if wrap:
        dth = wrap_angle(dth)
    return stack_features((c * dx + s * dy, -s * dx + c * dy, dth))


def nonholonomic_residual(q: torch.Tensor, q_dot: torch.Tensor) -> torch.Tensor:
    """Eq. 5: -xdot sin(theta) + ydot cos(theta); zero for a robot that does not skid."""
    return -q_dot[..., 0] * torch.sin(q[..., 2]) + q_dot[..., 1] * torch.cos(q[..., 2])


def accessibility_matrix(theta: torch.Tensor, L: float) -> torch.Tensor:
    """Eq. 9: the matrix [f, g, [f, g]] (..., 3, 3); its determinant is 1/L^2."""
    c, s = torch.cos(theta), torch.sin(theta)
    one, zero = torch.ones_like(theta), torch.zeros_like(theta)
    rows = [torch.stack(r, dim=-1) for r in ((0.5 * c, 0.5 * c, -s / L), (0.5 * s, 0.5 * s, c / L),
                                             (one / L, -one / L, zero))]
    return torch.stack(rows, dim=-2)


@dataclass(frozen=True)
class Unicycle:
    """Forward-Euler discretisation of eq. 4 with sample time ``Ts``.

    Args:
        L: distance between the wheels in metres (paper: 0.306).
        Ts: sample time in seconds (paper: 0.1)."""

    L: float = 0.306
    Ts: float = 0.1

    def __post_init__(self):
        for name in ("L", "Ts"):  # stored as floats: torch cannot take a huge int
            object.__setattr__(self, name, number(f"robot.{name}", getattr(self, name), 0, strict=True))

    def derivative(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Eq. 4: qdot (..., 3) for pose (..., 3) and wheel speeds (..., 2)."""
        vw = wheels_to_body(u, self.L)
        v, w, th = torch.broadcast_tensors(vw[..., 0], vw[..., 1], q[..., 2])
        return stack_features((v * torch.cos(th), v * torch.sin(th), w))

    def step(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One sample: q(k+1) = q(k) + Ts * qdot(q(k), u(k)); differentiable in q and u."""
        return q + self.Ts * self.derivative(q, u)

    def rollout(self, q0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Integrate wheel speeds u (..., N, 2) from q0 (..., 3); returns (..., N+1, 3).

        The Euler steps of :meth:`step` batched over time: the headings do not depend on
        x, y, so they and then x, y are cumulative sums (the same additions as a loop of
        :meth:`step`, in float64 equal to it to rounding; differentiable)."""
        u = u.expand(*q0.shape[:-1], *u.shape[-2:])
        th = self._headings(q0[..., 2], u)
        v = (u[..., 0] + u[..., 1]) / 2.0
        x = torch.cumsum(torch.cat((q0[..., 0, None], self.Ts * (v * torch.cos(th[..., :-1]))), -1), -1)
        y = torch.cumsum(torch.cat((q0[..., 1, None], self.Ts * (v * torch.sin(th[..., :-1]))), -1), -1)
        return torch.stack((x, y, th), dim=-1)

    def _headings(self, th0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """theta (..., N+1) of :meth:`rollout`."""
        w = self.Ts * ((u[..., 0] - u[..., 1]) / self.L)
        return torch.cumsum(torch.cat((th0[..., None], w), -1), -1)

    def rollout_inside(self, q0: torch.Tensor, u: torch.Tensor, lo: torch.Tensor,
                       hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rollouts that stay strictly inside ``lo < q < hi`` (3,) at every sample.

        For a batch q0 (B, 3), u (B, N, 2) returns ``ok`` (B,) and ``rollout(q0, u)[ok]``;
        the headings are checked first so x, y are only integrated for the few
        rollouts whose heading stays inside (rejection sampling keeps ~0.1%)."""
        th_min, th_max = torch.aminmax(self._headings(q0[:, 2], u), dim=-1)  # NaN -> rejected
        ok = (th_min > lo[2]) & (th_max < hi[2])
        idx = ok.nonzero().squeeze(1)
        q = self.rollout(q0[idx], u[idx])
        inside = ((q[..., :2] > lo[:2]) & (q[..., :2] < hi[:2])).all(dim=-1).all(dim=-1)
        ok[idx[~inside]] = False
        return ok, q[inside]

    def jacobian_u(self, q: torch.Tensor) -> torch.Tensor:
        """d q(k+1) / d u(k) (..., 3, 2), Ts times the input matrix of eq. 4: autograd through
        :meth:`step` (linear in u, so the wheel speeds it is taken at do not matter)."""
        flat = q.reshape(-1, 3)
        J = torch.func.vmap(torch.func.jacrev(self.step, argnums=1))(flat, flat.new_zeros(flat.shape[0], 2))
        return J.reshape(q.shape[:-1] + (3, 2))
