"""Hybrid PRBS excitation for identification (paper section 4, fig. 5).

Each wheel gets a random-amplitude PRBS (levels drawn uniformly, each held for a random
number of samples) with a small, faster PRBS superimposed. Unbounded, such a signal spins
the robot through tens of radians, far from anything the controller will see; with
``box`` set, realisations are drawn in batches and only those whose whole pose trajectory
stays inside the box are kept (rejection sampling, vectorised).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from .robot import Unicycle

__all__ = ["HybridPRBS", "ExcitationData", "prbs"]


def prbs(gen: torch.Generator, batch: int, n: int, lo: float, hi: float, hold: Sequence[int],
         small: float, small_hold: int = 1, dtype=torch.float64) -> torch.Tensor:
    """Random-amplitude PRBS (batch, n): levels ~ U(lo, hi) held U{hold[0]..hold[1]} samples,
    plus a +-small PRBS whose sign is redrawn every ``small_hold`` samples."""
    h0, h1 = int(hold[0]), int(hold[1])
    nseg = n // h0 + 1
    dur = torch.randint(h0, h1 + 1, (batch, nseg), generator=gen)
    # segment index of every sample: a cumulative count of the segment ends (the same as
    # searchsorted(ends, arange(n), right=True), which is twice as slow); every row's
    # ends are strictly increasing, and those past the end all land in column n
    ends = torch.cumsum(dur, dim=1).clamp_(max=n)
    idx = torch.zeros((batch, n + 1), dtype=torch.uint8).scatter_(1, ends, 1)[:, :n].cumsum(1, dtype=torch.int64)
    amp = lo + (hi - lo) * torch.rand((batch, nseg), generator=gen, dtype=dtype)
    out = torch.gather(amp, 1, idx)
    if small > 0:
        nsmall = -(-n // small_hold)
        bit = torch.randint(0, 2, (batch, nsmall), generator=gen)
        if small_hold > 1:
            bit = bit.repeat_interleave(small_hold, dim=1)[:, :n]
        # small * (2 bit - 1) is exactly -small or +small: look it up instead
        out += torch.take(torch.tensor([-small, small], dtype=dtype), bit)
    return out


@dataclass(frozen=True)
class ExcitationData:
    """Identification data: ``u`` (S, T, 2) wheel speeds, ``q`` (S, T+1, 3) poses."""

    u: torch.Tensor
    q: torch.Tensor
    trials: int

    @property
    def n_patterns(self) -> int:
        return self.u.shape[0] * self.u.shape[1]

    def split(self, n_first: int) -> tuple["ExcitationData", "ExcitationData"]:
        a = ExcitationData(self.u[:n_first], self.q[:n_first], self.trials)
        b = ExcitationData(self.u[n_first:], self.q[n_first:], self.trials)
        return a, b


@dataclass(frozen=True)
class HybridPRBS:
    """Config of the hybrid excitation signal.

    Args:
        n_patterns: samples per sequence (paper: 125).
        n_sequences: independent sequences (paper: 1); each starts at ``q0``.
        level_range: [lo, hi] m/s of the random-amplitude PRBS levels.
        hold: [min, max] samples a level is held.
        small_amplitude: m/s of the superimposed fast PRBS.
        small_hold: samples between sign changes of the fast PRBS.
        q0: start pose of every sequence.
        box: ``[[x_lo, y_lo, th_lo], [x_hi, y_hi, th_hi]]`` the excited poses must stay
            in, or None for an unbounded PRBS.
        batch: realisations simulated per rejection round.
        max_trials: give up (with a clear error) after this many realisations.
    """

    n_patterns: int = 125
    n_sequences: int = 1
    level_range: Sequence[float] = (-0.4, 1.4)
    hold: Sequence[int] = (4, 12)
    small_amplitude: float = 0.05
    small_hold: int = 1
    q0: Sequence[float] = (0.75, -0.1, math.pi / 2)
    box: Sequence[Sequence[float]] | None = ((-0.25, -1.25, -4.85), (1.75, 1.25, 2.05))
    batch: int = 20000
    max_trials: int = 2_000_000

    def __post_init__(self):
        # every check names the full config key and what is allowed, and raises ValueError
        # only (never a TypeError from a value of the wrong type)
        def is_num(v):
            try:
                return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            except OverflowError:  # an int beyond the float range
                return False

        def is_int(v):
            return is_num(v) and float(v).is_integer() and abs(v) < 2 ** 31

        def _show(v):
            if isinstance(v, (list, tuple)):
                return repr([list(a) if isinstance(a, (list, tuple)) else a for a in v])
            return repr(v)

        def pair(key, v, what):
            if isinstance(v, (str, bytes)) or not hasattr(v, "__len__") or len(v) != 2 or not all(map(is_num, v)):
                raise ValueError(f"excitation.{key}={_show(v)}: must be {what}")
            return [float(a) for a in v]

        for key, low in (("n_patterns", 2), ("n_sequences", 1), ("small_hold", 1), ("batch", 1),
                         ("max_trials", 1)):
            v = getattr(self, key)
            if not (is_int(v) and v >= low):
                raise ValueError(f"excitation.{key}={v!r}: must be an integer >= {low}")
        lo, hi = pair("level_range", self.level_range, "[lo, hi] m/s, two finite numbers with lo < hi")
        if not lo < hi:
            raise ValueError(f"excitation.level_range={_show(self.level_range)}: must be [lo, hi] with lo < hi")
        h = self.hold
        if (isinstance(h, (str, bytes)) or not hasattr(h, "__len__") or len(h) != 2 or not all(map(is_int, h))
                or not 1 <= h[0] <= h[1]):
            raise ValueError(f"excitation.hold={_show(h)}: must be [min, max] samples, integers with "
                             f"1 <= min <= max")
        if not (is_num(self.small_amplitude) and self.small_amplitude >= 0):
            raise ValueError(f"excitation.small_amplitude={self.small_amplitude!r}: must be a finite number >= 0")
        q0 = self.q0
        if isinstance(q0, (str, bytes)) or not hasattr(q0, "__len__") or len(q0) != 3 or not all(map(is_num, q0)):
            raise ValueError(f"excitation.q0={_show(q0)}: must be three finite numbers [x, y, theta]")
        if self.box is not None:
            b = self.box
            if (isinstance(b, (str, bytes)) or not hasattr(b, "__len__") or len(b) != 2
                    or not all(not isinstance(r, (str, bytes)) and hasattr(r, "__len__") and len(r) == 3
                               and all(map(is_num, r)) for r in b)):
                raise ValueError(f"excitation.box={_show(b)}: must be [[x_lo, y_lo, th_lo], [x_hi, y_hi, th_hi]] "
                                 f"of finite numbers, or null")
            blo, bhi = b
            if not all(a < c for a, c in zip(blo, bhi)):
                raise ValueError(f"excitation.box={_show(b)}: every lower bound must be below its upper bound")
            if not all(a < q < c for a, q, c in zip(blo, q0, bhi)):
                raise ValueError(f"excitation.box={_show(b)}: must contain excitation.q0={_show(q0)}")

    @property
    def u_range(self) -> tuple[float, float]:
        """Range the wheel speeds can take (levels plus the fast PRBS)."""
        return (self.level_range[0] - self.small_amplitude, self.level_range[1] + self.small_amplitude)

    def generate(self, robot: Unicycle, gen: torch.Generator, n_sequences: int | None = None,
                 dtype=torch.float64) -> ExcitationData:
        """Draw ``n_sequences`` realisations (default: the configured number)."""
        want = int(self.n_sequences if n_sequences is None else n_sequences)
        n = int(self.n_patterns)
        lo, hi = self.level_range
        q0 = torch.tensor(list(self.q0), dtype=dtype)
        kept_u, kept_q, trials = [], [], 0
        got = 0
        while got < want:
            if trials >= self.max_trials:
                raise RuntimeError(
                    f"excitation: only {got} of {want} PRBS realisations stayed inside the box "
                    f"after {trials} trials; widen excitation.box or narrow excitation.level_range")
            m = int(self.batch) if self.box is not None else want - got
            # (2, m, n) viewed as (m, n, 2): a plain copy instead of interleaving the wheels
            u = torch.stack([prbs(gen, m, n, lo, hi, self.hold, self.small_amplitude,
                                  self.small_hold, dtype) for _ in range(2)]).permute(1, 2, 0)
            trials += m
            with torch.inference_mode():
                if self.box is None:
                    q = robot.rollout(q0.expand(m, 3), u)
                else:
                    blo = torch.tensor(list(self.box[0]), dtype=dtype)
                    bhi = torch.tensor(list(self.box[1]), dtype=dtype)
                    if hasattr(robot, "rollout_inside"):
                        ok, q = robot.rollout_inside(q0.expand(m, 3), u, blo, bhi)
                    else:
                        q = robot.rollout(q0.expand(m, 3), u)
                        ok = ((q > blo) & (q < bhi)).all(dim=-1).all(dim=-1)
                        q = q[ok]
            if self.box is not None:
                u = u[ok]
            take = min(want - got, u.shape[0])
            kept_u.append(u[:take].clone(memory_format=torch.contiguous_format))
            kept_q.append(q[:take].clone(memory_format=torch.contiguous_format))
            got += take
        return ExcitationData(torch.cat(kept_u), torch.cat(kept_q), trials)
