"""Reference trajectories, by name.

A trajectory is a smooth planar curve ``p(t)``; the reference pose at sample k is ``(x_r, y_r, theta_r)`` with
theta_r the heading of the chord between successive samples (eq. 52), unwrapped. Every trajectory registers itself
under a name so that a config (or a user) can ask for it by that name."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Callable, ClassVar, Sequence

import numpy as np
import torch

from .checks import is_int, is_list, is_real, reals
from .robot import chord_speeds

__all__ = ["Reference", "Trajectory", "Lemniscate", "Circle", "Figure8", "Sinusoid", "Line", "RoundedSquare",
           "Waypoints", "Mixed", "register", "get", "names", "TRAJECTORIES"]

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
    """Build a registered trajectory; an unknown name or parameter gives a one-line error."""
    if name not in TRAJECTORIES:
        raise ValueError(f"unknown trajectory {name!r}; known: {', '.join(names())}")
    try:
        return TRAJECTORIES[name](**params)
    except TypeError as e:
        raise ValueError(f"trajectory {name}: {e}") from None


@dataclass(frozen=True)
class Reference:
    """A sampled reference.

    Attributes:
        t: (N+1,) sample times.
        q_ext: (N+1+lookahead, 3) reference poses; the samples past N let a controller look ahead at the last steps.
        v: (N+1+lookahead-1,) linear reference speed of each chord (m/s).
        omega: same, angular reference speed (rad/s).
        Ts: sample time."""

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
        difference: ``forward`` uses theta_r(k) = atan2 of q_r(k+1) - q_r(k), which makes exact tracking reachable
            for the Euler plant; ``backward`` is eq. 52 as printed (q_r(k) - q_r(k-1)), which lags by one sample."""

    period: float = 10.0
    q0: Sequence[float] | None = None
    difference: str = "forward"
    name: ClassVar[str] = "base"
    #: the parameters that must be > 0 (sizes, speeds)
    positive: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        # each parameter is checked against its default: a number for a number, as many numbers for a list of numbers,
        # a list for another list (a ValueError naming the key, never a TypeError from arithmetic)
        for f in fields(self):
            v, d = getattr(self, f.name), (0.0,) * 3 if f.name == "q0" else f.default
            if f.name == "period" or (v is None and (f.default is None or f.name == "q0")):
                continue  # period: checked below; q0 = null: start on the reference
            if is_real(d):
                # sizes in m, speeds in m/s, angles in rad: beyond 1e9 the samples overflow
                if not (is_real(v) and abs(v) <= 1e9 and (v > 0 or f.name not in self.positive)):
                    sign = "positive " if f.name in self.positive else ""
                    raise ValueError(f"trajectory.{f.name} must be a {sign}finite number (|value| <= 1e9), got {v!r}")
            elif reals(d) and not reals(v, len(d)):
                raise ValueError(f"trajectory.{f.name} must be {len(d)} finite numbers, got {v!r}")
            elif isinstance(d, (tuple, list)) and not is_list(v):
                raise ValueError(f"trajectory.{f.name} must be a list, got {v!r}")
        if not (is_real(self.period) and 0 < self.period <= 1e9):
            raise ValueError(f"trajectory.period must be a positive finite number of seconds (<= 1e9), "
                             f"got {self.period!r}")
        if not (isinstance(self.difference, str) and self.difference in ("forward", "backward")):
            raise ValueError(f"trajectory.difference must be 'forward' or 'backward', got {self.difference!r}")

    def position(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def start_pose(self) -> list[float]:
        """The robot's default start pose: ``q0`` or the reference's own first pose."""
        if self.q0 is not None:
            return [float(v) for v in self.q0]
        return self.reference(1, 0.1).q[0].tolist()

    def reference(self, n_steps: int, Ts: float, lookahead: int = 8, dtype: torch.dtype = torch.float64) -> Reference:
        """Sample k = 0..n_steps (+ lookahead) at interval Ts."""
        if n_steps < 1:
            raise ValueError(f"a reference needs at least one step, got n_steps={n_steps}")
        k = np.arange(-1, n_steps + lookahead + 2, dtype=np.float64)
        x, y = self.position(k * Ts)
        dx, dy = np.diff(x), np.diff(y)  # chord k -> k+1, index 0 is chord -1 -> 0
        heading = np.unwrap(np.arctan2(dy, dx))
        # theta_r(k) from chord k -> k+1 (forward) or k-1 -> k (backward)
        th = heading[1:] if self.difference == "forward" else heading[:-1]
        q = np.stack((x[1:-1], y[1:-1], th[: len(x) - 2]), axis=1)
        vw = chord_speeds(torch.as_tensor(q), Ts).T  # in float64, then cast like the poses
        as_t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)
        return Reference(t=as_t(np.arange(n_steps + 1) * Ts), q_ext=as_t(q), v=as_t(vw[0]), omega=as_t(vw[1]), Ts=Ts,
                         period_steps=int(round(self.period / Ts)))


@register("lemniscate")
@dataclass(frozen=True)
class Lemniscate(Trajectory):
    """Eq. 50-51: x = cx + ax sin(2 pi t / T), y = cy + ay sin(4 pi t / T).

    Defaults are the paper's: T = 10 s, ax = 0.75, ay = 1, centre (0.75, 0), start pose q(0) = [0.75, -0.1, pi/2]."""

    period: float = 10.0
    amplitude_x: float = 0.75
    amplitude_y: float = 1.0
    centre: Sequence[float] = (0.75, 0.0)
    q0: Sequence[float] | None = (0.75, -0.1, math.pi / 2)
    positive: ClassVar = ("amplitude_x", "amplitude_y")

    def position(self, t):
        w = 2.0 * math.pi / self.period
        return (self.centre[0] + self.amplitude_x * np.sin(w * t),
                self.centre[1] + self.amplitude_y * np.sin(2.0 * w * t))


@register("circle")
@dataclass(frozen=True)
class Circle(Trajectory):
    """A circle of ``radius`` about ``centre``, one lap per ``period``; ``direction`` +1 is
    counter-clockwise, -1 clockwise. Starts at angle ``phase`` (rad) on the circle."""

    period: float = 15.0
    radius: float = 0.8
    centre: Sequence[float] = (0.75, 0.0)
    direction: int = 1
    phase: float = 0.0
    positive: ClassVar = ("radius",)

    def __post_init__(self):
        super().__post_init__()
        if self.direction not in (1, -1):
            raise ValueError(f"trajectory.direction must be 1 or -1, got {self.direction!r}")

    def position(self, t):
        a = self.phase + self.direction * 2.0 * math.pi * t / self.period
        return self.centre[0] + self.radius * np.cos(a), self.centre[1] + self.radius * np.sin(a)


@register("figure8")
@dataclass(frozen=True)
class Figure8(Trajectory):
    """Gerono's lemniscate: x = cx + a cos(w t), y = cy + (a / 2) sin(2 w t) * scale_y,
    starting at its rightmost point (the paper's lemniscate starts at the crossing)."""

    period: float = 12.0
    amplitude: float = 0.9
    scale_y: float = 1.6
    centre: Sequence[float] = (0.75, 0.0)
    positive: ClassVar = ("amplitude", "scale_y")

    def position(self, t):
        w = 2.0 * math.pi / self.period
        return (self.centre[0] + self.amplitude * np.cos(w * t),
                self.centre[1] + 0.5 * self.amplitude * self.scale_y * np.sin(2.0 * w * t))


@register("sinusoid")
@dataclass(frozen=True)
class Sinusoid(Trajectory):
    """y oscillates with ``amplitude`` and ``period`` while x advances at ``speed``."""

    period: float = 10.0
    amplitude: float = 0.5
    speed: float = 0.19
    start: Sequence[float] = (-0.2, 0.0)
    positive: ClassVar = ("amplitude", "speed")

    def position(self, t):
        return self.start[0] + self.speed * t, self.start[1] + self.amplitude * np.sin(2.0 * math.pi * t / self.period)


@register("line")
@dataclass(frozen=True)
class Line(Trajectory):
    """A straight line from ``start`` at ``speed`` along ``heading`` (rad); ``period`` only sets a run's 'period'."""

    period: float = 10.0
    start: Sequence[float] = (-0.2, -0.8)
    heading: float = 0.7
    speed: float = 0.25
    positive: ClassVar = ("speed",)

    def position(self, t):
        return (self.start[0] + self.speed * t * math.cos(self.heading),
                self.start[1] + self.speed * t * math.sin(self.heading))


@register("rounded_square")
@dataclass(frozen=True)
class RoundedSquare(Trajectory):
    """A square of ``side`` with corners rounded to ``corner_radius`` (so the heading is continuous), counter-clockwise
    at constant speed, one lap per ``period``; starts in the middle of the bottom side heading +x."""

    period: float = 20.0
    side: float = 1.6
    corner_radius: float = 0.3
    centre: Sequence[float] = (0.75, 0.0)
    positive: ClassVar = ("side", "corner_radius")

    def __post_init__(self):
        super().__post_init__()
        if 2 * self.corner_radius > self.side:
            raise ValueError(f"trajectory.corner_radius must be at most side/2, got {self.corner_radius!r}")

    def position(self, t):
        r, h = self.corner_radius, 0.5 * self.side
        straight = self.side - 2 * r
        seg = straight + 0.5 * math.pi * r  # one side: its straight part and the corner after it
        s = np.mod(np.asarray(t) * (4 * seg) / self.period + 0.5 * straight, 4 * seg)  # start mid-bottom
        x, y = np.empty_like(s), np.empty_like(s)
        for i in range(4):
            # side i runs along direction phi = i * pi/2 starting after corner i-1
            phi = i * 0.5 * math.pi
            d = np.array([math.cos(phi), math.sin(phi)])
            n = np.array([-math.sin(phi), math.cos(phi)])  # inward normal (ccw)
            p0 = -h * n + (-h + r) * d  # start of the straight part of side i
            m = (s >= i * seg) & (s < (i + 1) * seg)
            si = s[m] - i * seg
            on_line = si < straight
            c = p0 + straight * d + r * n  # centre of the corner after side i
            a = (si - straight) / r - 0.5 * math.pi + phi
            x[m] = np.where(on_line, p0[0] + si * d[0], c[0] + r * np.cos(a))
            y[m] = np.where(on_line, p0[1] + si * d[1], c[1] + r * np.sin(a))
        return self.centre[0] + x, self.centre[1] + y


@register("waypoints")
@dataclass(frozen=True)
class Waypoints(Trajectory):
    """A smooth (C1, centripetal Catmull-Rom) spline through ``points`` at constant ``speed``, then along the final
    tangent; ``period`` is the time from the first point to the last (null: from the length and speed)."""

    points: Sequence[Sequence[float]] = ((0.0, -0.8), (0.8, -0.4), (1.4, 0.4), (0.6, 0.9), (0.0, 0.3))
    speed: float = 0.25
    period: float | None = None
    positive: ClassVar = ("speed",)

    def __post_init__(self):
        # checked before the base class: the period of null comes from the spline's length
        if not (is_list(self.points) and len(self.points) >= 2 and all(reals(p, 2) for p in self.points)):
            raise ValueError(f"trajectory.points must be a list of two or more [x, y] pairs of finite numbers, "
                             f"got {self.points!r}")
        arr = np.asarray([list(p) for p in self.points], dtype=np.float64)
        if (np.hypot(*np.diff(arr, axis=0).T) < 1e-9).any():
            raise ValueError("trajectory.points has repeated consecutive points")
        if not (is_real(self.speed) and self.speed > 0):
            raise ValueError(f"trajectory.speed must be a positive finite number, got {self.speed!r}")
        s_tab, xy_tab = self._table(arr)
        if self.period is None:
            object.__setattr__(self, "period", float(s_tab[-1] / self.speed))
        super().__post_init__()
        object.__setattr__(self, "_s", s_tab)
        object.__setattr__(self, "_xy", xy_tab)

    def _table(self, p: np.ndarray, per_segment: int = 400):
        ext = np.vstack((2 * p[0] - p[1], p, 2 * p[-1] - p[-2]))
        out = []
        for i in range(1, len(ext) - 2):
            p0, p1, p2, p3 = ext[i - 1], ext[i], ext[i + 1], ext[i + 2]
            t0 = 0.0
            t1 = t0 + np.linalg.norm(p1 - p0) ** 0.5
            t2 = t1 + np.linalg.norm(p2 - p1) ** 0.5
            t3 = t2 + np.linalg.norm(p3 - p2) ** 0.5
            tt = np.linspace(t1, t2, per_segment, endpoint=False)[:, None]
            a1 = (t1 - tt) / (t1 - t0) * p0 + (tt - t0) / (t1 - t0) * p1
            a2 = (t2 - tt) / (t2 - t1) * p1 + (tt - t1) / (t2 - t1) * p2
            a3 = (t3 - tt) / (t3 - t2) * p2 + (tt - t2) / (t3 - t2) * p3
            b1 = (t2 - tt) / (t2 - t0) * a1 + (tt - t0) / (t2 - t0) * a2
            b2 = (t3 - tt) / (t3 - t1) * a2 + (tt - t1) / (t3 - t1) * a3
            out.append((t2 - tt) / (t2 - t1) * b1 + (tt - t1) / (t2 - t1) * b2)
        out.append(p[-1:])
        xy = np.vstack(out)
        return np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T)))), xy

    def position(self, t):
        s = self.speed * np.asarray(t, dtype=np.float64)
        x = np.interp(s, self._s, self._xy[:, 0])
        y = np.interp(s, self._s, self._xy[:, 1])
        # outside the spline: continue along the end tangents at the same speed
        for mask, (i0, i1), s_edge in ((s > self._s[-1], (-2, -1), self._s[-1]), (s < 0, (0, 1), 0.0)):
            if mask.any():
                d = self._xy[i1] - self._xy[i0]
                d = d / np.linalg.norm(d)
                base = self._xy[-1] if s_edge else self._xy[0]
                x = np.where(mask, base[0] + (s - s_edge) * d[0], x)
                y = np.where(mask, base[1] + (s - s_edge) * d[1], y)
        return x, y


@register("mixed")
@dataclass(frozen=True)
class Mixed(Trajectory):
    """For training only: a random draw of trajectories (kinds and parameters) and start poses, one per training
    robot. Member 0 is always ``first`` (by default the paper's lemniscate from its start pose), so the run's tracking
    metrics stay comparable.

    Args:
        kinds: trajectory names to draw from.
        n: how many references per training rollout.
        steps: samples per reference (all the same length, so they batch).
        period_range: [lo, hi] seconds; each drawn trajectory's period is scaled into it.
        scale_range: [lo, hi] size factor applied to each kind's default size.
        start_noise: std of the start-pose offset (m, m, rad) for members 1..n-1.
        seed: the draw's own seed (offset by the run's seed)."""

    kinds: Sequence[str] = ("lemniscate", "circle", "figure8", "sinusoid", "line", "rounded_square")
    n: int = 16
    steps: int = 100
    period_range: Sequence[float] = (8.0, 20.0)
    scale_range: Sequence[float] = (0.6, 1.2)
    start_noise: Sequence[float] = (0.1, 0.1, 0.3)
    first: str = "lemniscate"
    period: float = 10.0
    seed: int = 0

    def __post_init__(self):
        super().__post_init__()
        known = ", ".join(n for n in names() if n != "mixed")
        if not len(self.kinds):  # the base class made sure it is a list
            raise ValueError(f"trajectory.kinds must be a non-empty list of trajectory names ({known}), got []")
        for key, k in [("kinds", k) for k in self.kinds] + [("first", self.first)]:
            if not isinstance(k, str) or k not in TRAJECTORIES or k == "mixed":
                raise ValueError(f"trajectory.{key}: unknown trajectory {k!r}; known: {known}")
        for key in ("n", "steps", "seed"):
            low = 0 if key == "seed" else 1
            if not is_int(getattr(self, key), low):
                raise ValueError(f"trajectory.{key} must be an integer >= {low}, got {getattr(self, key)!r}")
        for key, top in (("period_range", 1e9), ("scale_range", 1e3)):
            v = getattr(self, key)
            if not (reals(v, 2) and all(0 < a <= top for a in v) and v[0] <= v[1]):
                raise ValueError(f"trajectory.{key} must be [lo, hi] with 0 < lo <= hi <= {top:g}, got {v!r}")
        if not (reals(self.start_noise, 3) and min(self.start_noise) >= 0):
            raise ValueError(f"trajectory.start_noise must be three non-negative numbers (m, m, rad), "
                             f"got {self.start_noise!r}")

    def _draw(self, rng: np.random.Generator, kind: str) -> Trajectory:
        cls = TRAJECTORIES[kind]
        base = cls()
        f = rng.uniform(*self.scale_range)
        params = {"period": rng.uniform(*self.period_range)}
        for scaled in ("radius", "amplitude", "amplitude_x", "amplitude_y", "side", "corner_radius", "speed"):
            if hasattr(base, scaled):
                params[scaled] = getattr(base, scaled) * f
        if hasattr(base, "direction"):
            params["direction"] = int(rng.choice([-1, 1]))
        if hasattr(base, "phase"):
            params["phase"] = float(rng.uniform(0, 2 * math.pi))
        if hasattr(base, "heading") and kind == "line":
            params["heading"] = float(rng.uniform(-math.pi, math.pi))
        if kind == "lemniscate":
            params["q0"] = None
        return cls(**params)

    def members(self, run_seed: int = 0) -> list[Trajectory]:
        rng = np.random.default_rng([int(self.seed), int(run_seed)])
        return [TRAJECTORIES[self.first]()] + [self._draw(rng, str(rng.choice(list(self.kinds))))
                                               for _ in range(int(self.n) - 1)]

    def batch(self, Ts: float, run_seed: int = 0, dtype=torch.float64):
        """(Reference batched over members, start poses (n, 3))."""
        rng = np.random.default_rng([int(self.seed), int(run_seed), 1])
        mem = self.members(run_seed)
        refs = [m.reference(int(self.steps), Ts, dtype=dtype) for m in mem]
        q0 = [torch.tensor(mem[0].start_pose(), dtype=dtype)] + [
            r.q[0] + torch.as_tensor(rng.normal(0, 1, 3) * np.asarray(self.start_noise), dtype=dtype) for r in refs[1:]]
        ref = Reference(t=refs[0].t, q_ext=torch.stack([r.q_ext for r in refs]), v=torch.stack([r.v for r in refs]),
                        omega=torch.stack([r.omega for r in refs]), Ts=Ts, period_steps=int(self.steps))
        return ref, torch.stack(q0), refs[0]

    def position(self, t):
        return TRAJECTORIES[self.first]().position(t)

    def start_pose(self):
        return TRAJECTORIES[self.first]().start_pose()
