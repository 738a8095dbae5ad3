"""Tracking metrics of a closed-loop run (definitions in the README)."""
from __future__ import annotations

import math

import torch

from .robot import wrap_angle

__all__ = ["tracking_metrics"]


def tracking_metrics(q_ref: torch.Tensor, q: torch.Tensor, u: torch.Tensor,
                     period_steps: int | None = None) -> dict:
    """Metrics over k = 1..N of a run with reference ``q_ref`` (N+1, 3), poses ``q`` (N+1, 3)
    and applied wheel speeds ``u`` (N, 2).

    mse: mean of (x_r-x)^2 + (y_r-y)^2 + wrap(theta_r-theta)^2; position_rmse: sqrt of the
    mean squared distance; max_position_error; heading_rmse; control_effort: mean of
    VR^2 + VL^2; control_smoothness: mean of |u(k) - u(k-1)|^2 over k = 1..N-1. With
    ``period_steps``, the same mse and position RMSE per period and for the last one.
    """
    e = q_ref[1:] - q[1:]
    ex, ey, eth = e[:, 0], e[:, 1], wrap_angle(e[:, 2])
    d2 = ex ** 2 + ey ** 2
    sq = d2 + eth ** 2
    du = u[1:] - u[:-1]
    out = {
        "mse": float(sq.mean()),
        "position_rmse": float(d2.mean().sqrt()),
        "max_position_error": float(d2.sqrt().max()),
        "heading_rmse": float((eth ** 2).mean().sqrt()),
        "control_effort": float((u ** 2).sum(-1).mean()),
        "control_smoothness": float((du ** 2).sum(-1).mean()) if len(du) else 0.0,
    }
    if period_steps:
        n = sq.shape[0]
        per_mse, per_rmse = [], []
        for start in range(0, n, period_steps):
            sl = slice(start, min(n, start + period_steps))
            per_mse.append(float(sq[sl].mean()))
            per_rmse.append(float(d2[sl].mean().sqrt()))
        out["per_period_mse"] = per_mse
        out["per_period_position_rmse"] = per_rmse
        out["final_period_mse"] = per_mse[-1]
        out["final_period_position_rmse"] = per_rmse[-1]
    for k, v in out.items():
        vals = v if isinstance(v, list) else [v]
        if not all(math.isfinite(x) for x in vals):
            out["finite"] = False
    return out
