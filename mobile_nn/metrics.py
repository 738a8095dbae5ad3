"""Tracking metrics of a closed-loop run (definitions in docs/outputs.md)."""
from __future__ import annotations

import math

import torch

from .robot import wrap_angle

__all__ = ["tracking_metrics", "tracking_terms"]


def tracking_terms(q_ref: torch.Tensor, q: torch.Tensor, u: torch.Tensor):
    """Per step, differentiably: the squared position and heading errors over k = 1..N and the change of command
    u(k) - u(k-1) over k = 1..N-1, the terms every metric below averages."""
    e = q_ref[1:] - q[1:]
    return e[:, 0] ** 2 + e[:, 1] ** 2, wrap_angle(e[:, 2]) ** 2, u[1:] - u[:-1]


def tracking_metrics(q_ref: torch.Tensor, q: torch.Tensor, u: torch.Tensor, period_steps: int | None = None) -> dict:
    """Metrics over k = 1..N of a run with reference ``q_ref`` (N+1, 3), poses ``q`` (N+1, 3)
    and applied wheel speeds ``u`` (N, 2).

    mse: mean of (x_r-x)^2 + (y_r-y)^2 + wrap(theta_r-theta)^2; position_rmse: sqrt of the
    mean squared distance; max_position_error; heading_rmse; control_effort: mean of
    VR^2 + VL^2; control_smoothness: mean of |u(k) - u(k-1)|^2 over k = 1..N-1. With
    ``period_steps``, the same mse and position RMSE per period and for the last one."""
    d2, eth2, du = tracking_terms(q_ref, q, u)
    sq = d2 + eth2
    out = {"mse": float(sq.mean()), "position_rmse": float(d2.mean().sqrt()),
           "max_position_error": float(d2.sqrt().max()), "heading_rmse": float(eth2.mean().sqrt()),
           "control_effort": float((u ** 2).sum(-1).mean()),
           "control_smoothness": float((du ** 2).sum(-1).mean()) if len(du) else 0.0}
    if period_steps:
        starts = range(0, sq.shape[0], period_steps)
        per_mse = [float(sq[s:s + period_steps].mean()) for s in starts]
        per_rmse = [float(d2[s:s + period_steps].mean().sqrt()) for s in starts]
        out.update(per_period_mse=per_mse, per_period_position_rmse=per_rmse, final_period_mse=per_mse[-1],
                   final_period_position_rmse=per_rmse[-1])
    if not all(math.isfinite(x) for v in out.values() for x in (v if isinstance(v, list) else [v])):
        out["finite"] = False
    return out
