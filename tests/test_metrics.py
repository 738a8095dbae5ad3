"""tracking_metrics: per-period values and a diverged run."""
import math

import torch

from mobile_nn.metrics import tracking_metrics


def _run(n=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    q_ref = torch.randn(n + 1, 3, generator=g, dtype=torch.float64)
    q = q_ref + 0.1 * torch.randn(n + 1, 3, generator=g, dtype=torch.float64)
    return q_ref, q, torch.randn(n, 2, generator=g, dtype=torch.float64)


def test_per_period_values_are_the_metrics_of_each_slice():
    q_ref, q, u = _run()
    m = tracking_metrics(q_ref, q, u, period_steps=5)  # periods of 5, 5 and 2 samples
    assert len(m["per_period_mse"]) == 3 and "finite" not in m
    for i, (a, b) in enumerate(((0, 6), (5, 11), (10, 13))):
        part = tracking_metrics(q_ref[a:b], q[a:b], u[a:b - 1])
        assert math.isclose(m["per_period_mse"][i], part["mse"], rel_tol=1e-12)
        assert math.isclose(m["per_period_position_rmse"][i], part["position_rmse"], rel_tol=1e-12)
    assert m["final_period_mse"] == m["per_period_mse"][-1]


def test_a_non_finite_pose_is_reported_not_raised():
    q_ref, q, u = _run()
    q[4, 0] = float("nan")
    m = tracking_metrics(q_ref, q, u, period_steps=5)
    assert m["finite"] is False and math.isnan(m["mse"])
