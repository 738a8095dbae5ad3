"""Reference trajectories, by name.

A trajectory is a smooth planar curve ``p(t)``; the reference pose at sample k is
``(x_r, y_r, theta_r)`` with theta_r the heading of the chord between successive
samples (eq. 52), unwrapped. Every trajectory registers itself under a name so that a
config (or a user) can ask for it by that name.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, ClassVar, Sequence

import numpy as np
import torch

__all__ = ["Reference", "Trajectory", "Lemniscate", "register", "get", "names", "TRAJECTORIES"]

TRAJECTORIES: dict[str, type["Trajectory"]] = {}


def register(name: str) -> Callable[[type], type]:
    """Class decorator: make a trajectory available as ``trajectory=<name>``."""

    def deco(cls):
        if name in TRAJECTORIES:
            raise ValueError(f"trajectory {name!r} registered twice")
        cls.name = name
        TRAJECTORIES[name] = cls
        return cls

    return deco


def names() -> list[str]:
    return sorted(TRAJECTORIES)


def get(name: str, **params) -> "Trajectory":
    """Build a registered trajectory; unknown names give a one-line error."""
    if name not in TRAJECTORIES:
        raise ValueError(f"unknown trajectory {name!r}; known: {', '.join(names())}")
    return TRAJECTORIES[name](**params)


@dataclass(frozen=True)
class Reference:
    """A sampled reference.

    Attributes:
        t: (N+1,) sample times.
        q_ext: (N+1+lookahead, 3) reference poses; the samples past N let a controller
            look ahead at the last steps.
        v: (N+1+lookahead-1,) linear reference speed of each chord (m/s).
        omega: same, angular reference speed (rad/s).
        Ts: sample time.
    """

    t: torch.Tensor
    q_ext: torch.Tensor
    v: torch.Tensor
    omega: torch.Tensor
    Ts: float
    period_steps: int

    @property
    def n_steps(self) -> int:
        return self.t.shape[0] - 1

    @property
    def q(self) -> torch.Tensor:
        """(N+1, 3) reference poses for k = 0..N."""
        return self.q_ext[: self.n_steps + 1]


@dataclass(frozen=True)
class Trajectory:
    """Base class: subclasses define ``position(t) -> (x, y)`` as numpy arrays.

    Args:
        period: seconds per lap (or the length unit of a non-periodic curve).
        q0: default start pose of the robot ``[x, y, theta]``.
        difference: ``forward`` uses theta_r(k) = atan2 of q_r(k+1) - q_r(k), which makes
            exact tracking reachable for the Euler plant; ``backward`` is eq. 52 as
            printed (q_r(k) - q_r(k-1)), which lags by one sample.
    """

    period: float = 10.0
    q0: Sequence[float] | None = None
    difference: str = "forward"
    name: ClassVar[str] = "base"

    def __post_init__(self):
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"trajectory.period must be a positive finite number, got {self.period!r}")
        if self.difference not in ("forward", "backward"):
            raise ValueError(f"trajectory.difference must be 'forward' or 'backward', got {self.difference!r}")
        if self.q0 is not None:
            q0 = list(self.q0)
            if len(q0) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in q0):
                raise ValueError(f"trajectory.q0 must be three finite numbers [x, y, theta], got {self.q0!r}")

    def position(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def start_pose(self) -> list[float]:
        """The robot's default start pose: ``q0`` or the reference's own first pose."""
        if self.q0 is not None:
            return [float(v) for v in self.q0]
        return self.reference(1, 0.1).q[0].tolist()

    def reference(self, n_steps: int, Ts: float, lookahead: int = 8,
                  dtype: torch.dtype = torch.float64) -> Reference:
        """Sample k = 0..n_steps (+ lookahead) at interval Ts."""
        if n_steps < 1:
            raise ValueError(f"a reference needs at least one step, got n_steps={n_steps}")
        k = np.arange(-1, n_steps + lookahead + 2, dtype=np.float64)
        x, y = self.position(k * Ts)
        dx, dy = np.diff(x), np.diff(y)  # chord k -> k+1, index 0 is chord -1 -> 0
        heading = np.unwrap(np.arctan2(dy, dx))
        if self.difference == "forward":
            th = heading[1:]  # theta_r(k) from chord k -> k+1
        else:
            th = heading[:-1]  # theta_r(k) from chord k-1 -> k
        q = np.stack((x[1:-1], y[1:-1], th[: len(x) - 2]), axis=1)
        dq = np.diff(q, axis=0)
        v = np.hypot(dq[:, 0], dq[:, 1]) / Ts
        omega = dq[:, 2] / Ts
        t = np.arange(n_steps + 1) * Ts
        as_t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)
        return Reference(t=as_t(t), q_ext=as_t(q), v=as_t(v), omega=as_t(omega), Ts=Ts,
                         period_steps=int(round(self.period / Ts)))


@register("lemniscate")
@dataclass(frozen=True)
class Lemniscate(Trajectory):
    """Eq. 50-51: x = cx + ax sin(2 pi t / T), y = cy + ay sin(4 pi t / T).

    Defaults are the paper's: T = 10 s, ax = 0.75, ay = 1, centre (0.75, 0), and the
    start pose q(0) = [0.75, -0.1, pi/2].
    """

    period: float = 10.0
    amplitude_x: float = 0.75
    amplitude_y: float = 1.0
    centre: Sequence[float] = (0.75, 0.0)
    q0: Sequence[float] | None = (0.75, -0.1, math.pi / 2)

    def position(self, t):
        w = 2.0 * math.pi / self.period
        return (self.centre[0] + self.amplitude_x * np.sin(w * t),
                self.centre[1] + self.amplitude_y * np.sin(2.0 * w * t))
