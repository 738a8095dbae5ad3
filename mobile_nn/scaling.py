"""Fixed affine scalings between physical units and network units.

Networks see wheel speeds, poses and pose increments in roughly [-1, 1]. The scalings
come from the excitation's design (its wheel-speed range and pose box), not from the
data, so that a predictor and the controller trained through it agree on units, and a
saved checkpoint carries everything needed to use it."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import torch

__all__ = ["Scaling"]


@dataclass(frozen=True)
class Scaling:
    """Physical = centre + scale * network value.

    Attributes:
        u_centre, u_scale: wheel speeds (m/s), same for both wheels.
        q_centre, q_scale: pose (x, y, theta); x and y share one scale so that rotations
            commute with the scaling.
        d_scale: largest |pose increment| in one sample, the unit of increment outputs."""

    u_centre: float
    u_scale: float
    q_centre: Sequence[float]
    q_scale: Sequence[float]
    d_scale: Sequence[float]

    @classmethod
    def from_design(cls, u_range: Sequence[float], box: Sequence[Sequence[float]] | None,
                    Ts: float, L: float, q_data: torch.Tensor | None = None) -> "Scaling":
        """Scalings from the excitation's wheel-speed range and pose box (or, without a
        box, from the range the excitation data actually covered)."""
        lo, hi = float(u_range[0]), float(u_range[1])
        if box is not None:
            qlo, qhi = ([float(v) for v in b] for b in box)
        elif q_data is None:
            raise ValueError("an unbounded excitation needs its data to derive the pose scaling")
        else:
            qlo, qhi = (x.tolist() for x in torch.aminmax(q_data.reshape(-1, 3), dim=0))
        qc = [0.5 * (a + b) for a, b in zip(qlo, qhi)]
        qs = [max(0.5 * (b - a), 1e-6) for a, b in zip(qlo, qhi)]
        qs[0] = qs[1] = max(qs[0], qs[1])
        vmax = max(abs(lo), abs(hi))
        ds = [Ts * vmax, Ts * vmax, Ts * (hi - lo) / L]
        return cls(0.5 * (lo + hi), 0.5 * (hi - lo), qc, qs, ds)

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, (list, tuple)) else float(v)) for k, v in asdict(self).items()}
