"""The best any controller could do on the paper's lemniscate from q(0): for each weight lam,
the command sequence u(0..N-1) that minimises tracking MSE + lam * smoothness on the true
robot, found by L-BFGS (torch.optim) on autograd through the unicycle's rollout.

Both terms are those of :func:`mobile_nn.metrics.tracking_metrics` (mean over k = 1..N of
dx^2 + dy^2 + wrap(dtheta)^2; mean |u(k) - u(k-1)|^2 over k = 1..N-1), so the points are a
lower bound of every controller's tracking-smoothness frontier in ``scripts/compare.py``'s
paper_lemniscate scenario: a feedback law cannot beat the open-loop optimum of its own start.

    .venv/bin/python benchmarks/tracking_front.py [--weights 0 0.002 0.005 0.01] [--out <json>]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import machine, table, write_result  # noqa: E402

from mobile_nn.baselines import _feedforward, _lemniscate_setup  # noqa: E402
from mobile_nn.metrics import tracking_metrics, tracking_terms  # noqa: E402


def optimum(lam: float, plant, ref, q0) -> dict:
    """The open-loop optimum at weight ``lam``, started from the reference chords' wheel speeds."""
    n = ref.n_steps
    u = _feedforward(ref, plant.L)[:n].contiguous().clone().requires_grad_(True)
    opt = torch.optim.LBFGS([u], max_iter=500, tolerance_grad=1e-12, tolerance_change=1e-15, history_size=50,
                            line_search_fn="strong_wolfe")

    def objective():
        d2, th2, du = tracking_terms(ref.q, plant.rollout(q0, u), u)
        return (d2 + th2).mean() + lam * (du ** 2).sum(-1).mean()

    def closure():
        opt.zero_grad()
        loss = objective()
        loss.backward()
        return loss

    for _ in range(5):
        opt.step(closure)
    with torch.no_grad():
        m = tracking_metrics(ref.q, plant.rollout(q0, u), u)
    return {"weight": lam, "mse": m["mse"], "smoothness": m["control_smoothness"]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01])
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if any(not (w >= 0) for w in a.weights):
        sys.exit("error: --weights must be non-negative")
    plant, ref, q0 = _lemniscate_setup()
    rows = [optimum(w, plant, ref, q0) for w in a.weights]
    res = {"points": rows, "machine": machine(),
           "command": "python benchmarks/tracking_front.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    path = write_result("tracking_front", res, a.out)
    print(table([(f"{r['weight']:g}", f"{r['mse']:.3e}", f"{r['smoothness']:.4f}") for r in rows],
                ("weight", "tracking MSE", "smoothness")))
    print(f"-> {path}")
    return res


if __name__ == "__main__":
    main()
