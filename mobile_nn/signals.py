"""Hybrid PRBS excitation for identification (paper section 4, fig. 5).

Each wheel gets a random-amplitude PRBS (levels drawn uniformly, each held for a random
number of samples) with a small, faster PRBS superimposed. Unbounded, such a signal spins
the robot through tens of radians, far from anything the controller will see; with
``box`` set, realisations are drawn in batches and only those whose whole pose trajectory
stays inside the box are kept (rejection sampling, vectorised)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from .checks import is_int, is_list, is_real, reals
from .errors import ConfigError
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
        max_trials: give up (with a clear error) after this many realisations."""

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
        def fail(key, why):  # names the full config key and what is allowed
            v = getattr(self, key)
            if isinstance(v, (list, tuple)):
                v = [list(a) if isinstance(a, (list, tuple)) else a for a in v]
            raise ValueError(f"excitation.{key}={v!r}: {why}")

        for key, low in (("n_patterns", 2), ("n_sequences", 1), ("small_hold", 1), ("batch", 1), ("max_trials", 1)):
            if not is_int(getattr(self, key), low):
                fail(key, f"must be an integer >= {low}")
        if not (reals(self.level_range, 2) and self.level_range[0] < self.level_range[1]):
            fail("level_range", "must be [lo, hi] m/s, two finite numbers with lo < hi")
        h = self.hold
        if not (is_list(h, 2) and all(is_int(a, 1) for a in h) and h[0] <= h[1]):
            fail("hold", "must be [min, max] samples, integers with 1 <= min <= max")
        if not (is_real(self.small_amplitude) and self.small_amplitude >= 0):
            fail("small_amplitude", "must be a finite number >= 0")
        if not reals(self.q0, 3):
            fail("q0", "must be three finite numbers [x, y, theta]")
        b = self.box
        if b is not None:
            if not (is_list(b, 2) and all(reals(r, 3) for r in b)):
                fail("box", "must be [[x_lo, y_lo, th_lo], [x_hi, y_hi, th_hi]] of finite numbers, or null")
            if not all(a < c for a, c in zip(*b)):
                fail("box", "every lower bound must be below its upper bound")
            if not all(a < q < c for a, q, c in zip(b[0], self.q0, b[1])):
                fail("box", f"must contain excitation.q0={list(self.q0)!r}")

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
        kept_u, kept_q, trials, got = [], [], 0, 0
        if self.box is not None:
            blo, bhi = (torch.tensor(list(b), dtype=dtype) for b in self.box)
        while got < want:
            if trials >= self.max_trials:
                raise ConfigError(f"excitation: only {got} of {want} PRBS realisations stayed inside the box "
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
                    ok, q = robot.rollout_inside(q0.expand(m, 3), u, blo, bhi)
            if self.box is not None:
                u = u[ok]
            take = min(want - got, u.shape[0])
            kept_u.append(u[:take].clone(memory_format=torch.contiguous_format))
            kept_q.append(q[:take].clone(memory_format=torch.contiguous_format))
            got += take
        return ExcitationData(torch.cat(kept_u), torch.cat(kept_q), trials)
