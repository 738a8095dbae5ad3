"""Robustness knobs for evaluation: what stands between the controller and the plant.

Order at every sample k (documented in docs/evaluation.md):
  measured pose  q_meas = q + N(0, noise_std)
  command        u_cmd  = controller(q_meas)
  saturation     clip to |V| <= v_max                    (the motor driver's limit)
  disturbance    + d(k)  (constant, step at time T, or random)
  wheel scale    V_R * (1 + mismatch.right_wheel), V_L * (1 + mismatch.left_wheel)
  dynamics       optional velocity loop (mass, inertia) -> the wheel speeds actually reached
  plant          Euler step of eq. 4 with the true axle length L * (1 + mismatch.L)
The rollout keeps the applied wheel speeds and the true L, so replaying eq. 4 reproduces q."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import torch

from .checks import is_int, number, reals
from .robot import Unicycle, body_to_wheels, wheels_to_body

__all__ = ["Scenario", "Disturbance", "Mismatch", "Dynamics", "Actuation"]


def _floats(key, v, n, nonneg=False):
    """``v`` as ``n`` floats in its own kind of sequence (torch cannot take a Python int
    beyond int64), else a ValueError naming ``key``."""
    if not reals(v, n):
        raise ValueError(f"{key} must be {n} finite numbers, got {v!r}")
    if nonneg and min(v) < 0:
        raise ValueError(f"{key} must be non-negative, got {list(v)!r}")
    return (tuple if isinstance(v, tuple) else list)(float(a) for a in v)


def _set(obj, **values) -> None:
    for k, v in values.items():
        object.__setattr__(obj, k, v)


@dataclass(frozen=True)
class Disturbance:
    """Additive wheel-speed disturbance (m/s): ``none``, ``constant`` (value from k = 0),
    ``step`` (value from time ``time`` on) or ``random`` (Gaussian, std per wheel)."""

    kind: str = "none"
    value: Sequence[float] = (0.0, 0.0)
    time: float = 0.0
    std: Sequence[float] = (0.0, 0.0)

    def __post_init__(self):
        if not (isinstance(self.kind, str) and self.kind in ("none", "constant", "step", "random")):
            raise ValueError(f"scenario.disturbance.kind must be none|constant|step|random, got {self.kind!r}")
        _set(self, value=_floats("scenario.disturbance.value", self.value, 2),
             std=_floats("scenario.disturbance.std", self.std, 2, nonneg=True),
             time=number("scenario.disturbance.time", self.time, 0))


@dataclass(frozen=True)
class Mismatch:
    """The true plant differs from the nominal one: fractions (0.1 = +10%)."""

    L: float = 0.0
    right_wheel: float = 0.0
    left_wheel: float = 0.0

    def __post_init__(self):
        _set(self, **{k: number(f"scenario.mismatch.{k}", getattr(self, k), -1, strict=True)
                      for k in ("L", "right_wheel", "left_wheel")})


@dataclass(frozen=True)
class Dynamics:
    """A plant with inertia instead of pure kinematics: the body's linear and angular
    speeds follow the commanded ones through a velocity loop acting on mass and inertia.

    ``first_order``: F = kp_v (v_cmd - v), tau = kp_w (w_cmd - w), i.e. time constants
    mass / kp_v and inertia / kp_w. ``pd`` adds kd terms on the speed-error rate.
    Integrated with ``substeps`` Euler steps per sample; the pose moves with the wheel
    speeds reached at the start of each sample (so the rollout stays eq. 4-replayable)."""

    kind: str = "none"
    mass: float = 9.0
    inertia: float = 5.0
    kp_v: float = 90.0
    kp_w: float = 50.0
    kd_v: float = 0.0
    kd_w: float = 0.0
    substeps: int = 10

    def __post_init__(self):
        if not (isinstance(self.kind, str) and self.kind in ("none", "first_order", "pd")):
            raise ValueError(f"scenario.dynamics.kind must be none|first_order|pd, got {self.kind!r}")
        _set(self, **{k: number(f"scenario.dynamics.{k}", getattr(self, k), 0, strict=not k.startswith("kd"))
                      for k in ("mass", "inertia", "kp_v", "kp_w", "kd_v", "kd_w")})
        if not is_int(self.substeps, 1):
            raise ValueError(f"scenario.dynamics.substeps must be an integer >= 1, got {self.substeps!r}")
        _set(self, substeps=int(self.substeps))


@dataclass(frozen=True)
class Scenario:
    """Evaluation conditions; every knob defaults to off.

    Args:
        periods: run length in periods of the trajectory.
        q0_offset: added to the trajectory's start pose (m, m, rad).
        noise_std: Gaussian pose-measurement noise, std per component.
        v_max: wheel-speed saturation (m/s), null = none.
        disturbance, mismatch, dynamics: see their classes.
        seed: seed of the noise and random disturbance draws."""

    periods: float = 1.0
    q0_offset: Sequence[float] = (0.0, 0.0, 0.0)
    noise_std: Sequence[float] = (0.0, 0.0, 0.0)
    v_max: float | None = None
    disturbance: Disturbance = field(default_factory=Disturbance)
    mismatch: Mismatch = field(default_factory=Mismatch)
    dynamics: Dynamics = field(default_factory=Dynamics)
    seed: int = 0
    name: str = "default"

    def __post_init__(self):
        _set(self, periods=number("scenario.periods", self.periods, 0, strict=True),
             q0_offset=_floats("scenario.q0_offset", self.q0_offset, 3),
             noise_std=_floats("scenario.noise_std", self.noise_std, 3, nonneg=True),
             v_max=number("scenario.v_max", self.v_max, 0, strict=True, none=True))
        if not is_int(self.seed, 0, 2 ** 63):
            raise ValueError(f"scenario.seed must be a non-negative integer, got {self.seed!r}")
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"scenario.name must be a non-empty string, got {self.name!r}")
        for k, cls in (("disturbance", Disturbance), ("mismatch", Mismatch), ("dynamics", Dynamics)):
            v = getattr(self, k)
            if isinstance(v, dict):
                try:
                    _set(self, **{k: cls(**v)})
                except TypeError as e:
                    raise ValueError(f"scenario.{k}: {e}") from None
            elif not isinstance(v, cls):
                raise ValueError(f"scenario.{k} must be a mapping of its knobs "
                                 f"({', '.join(cls.__dataclass_fields__)}), got {v!r}")

    def true_plant(self, nominal: Unicycle) -> Unicycle:
        return Unicycle(L=nominal.L * (1.0 + self.mismatch.L), Ts=nominal.Ts)

    def actuation(self, nominal: Unicycle, batch_shape=(), dtype=torch.float64) -> "Actuation":
        return Actuation(self, self.true_plant(nominal), batch_shape, dtype)


class Actuation:
    """Stateful path from a command to the wheel speeds the plant integrates."""

    def __init__(self, sc: Scenario, plant: Unicycle, batch_shape, dtype):
        self.sc, self.plant = sc, plant
        self.gen = torch.Generator().manual_seed(int(sc.seed) + 7)
        self.noise_std = torch.tensor(list(sc.noise_std), dtype=dtype)
        self.scale = torch.tensor([1.0 + sc.mismatch.right_wheel, 1.0 + sc.mismatch.left_wheel], dtype=dtype)
        self.vel = torch.zeros(tuple(batch_shape) + (2,), dtype=dtype)  # (v, w) of the dynamic plant
        self.prev_err = None
        self.dtype = dtype

    def measure(self, q: torch.Tensor) -> torch.Tensor:
        if not bool((self.noise_std > 0).any()):
            return q
        return q + torch.randn(q.shape, generator=self.gen, dtype=q.dtype) * self.noise_std

    def apply(self, k: int, u_cmd: torch.Tensor) -> torch.Tensor:
        sc, u = self.sc, u_cmd
        if sc.v_max is not None:
            u = u.clamp(-sc.v_max, sc.v_max)
        d = sc.disturbance
        if d.kind == "constant" or (d.kind == "step" and k * self.plant.Ts >= d.time):
            u = u + torch.tensor(list(d.value), dtype=u.dtype)
        elif d.kind == "random":
            u = u + torch.randn(u.shape, generator=self.gen, dtype=u.dtype) * torch.tensor(list(d.std), dtype=u.dtype)
        u = u * self.scale
        if sc.dynamics.kind != "none":
            u = self._dynamics(u)
        return u

    def _dynamics(self, u_target: torch.Tensor) -> torch.Tensor:
        """Advance the velocity loop one sample; return the wheel speeds at its start."""
        dy = self.sc.dynamics
        applied = body_to_wheels(self.vel, self.plant.L)
        target = wheels_to_body(u_target, self.plant.L)
        h = self.plant.Ts / int(dy.substeps)
        inv_m = torch.tensor([1.0 / dy.mass, 1.0 / dy.inertia], dtype=self.dtype)
        kp = torch.tensor([dy.kp_v, dy.kp_w], dtype=self.dtype)
        kd = torch.tensor([dy.kd_v, dy.kd_w], dtype=self.dtype)
        vel = self.vel.expand(target.shape).clone()
        for _ in range(int(dy.substeps)):
            err = target - vel
            force = kp * err
            if dy.kind == "pd" and self.prev_err is not None:
                force = force + kd * (err - self.prev_err) / h
            self.prev_err = err
            vel = vel + h * inv_m * force
        self.vel = vel
        return applied.expand(target.shape)
