"""The classical baselines on the paper's lemniscate from the paper's start pose, one line
per run: tracking MSE, peak wheel speed, time per step and, for the NMPC, solve-time
statistics (how the defaults in conf/controller/ were chosen).

    python benchmarks/baselines_report.py [--horizons 5 8 10] [--solvers sqp_qrqp ipopt]
        [--hessians exact gauss-newton] [--v-max 1.0 0.8] [--offsets 5] [--steps 100]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from mobile_nn.baselines import NMPC, NMPC_HESSIANS, NMPC_SOLVERS, Kanayama, _lemniscate_setup, _run  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Classical baselines on the paper's lemniscate "
                                             "from the paper's start pose (one line per run).")
    ap.add_argument("--steps", type=int, default=100, help="samples (100 = one period)")
    ap.add_argument("--horizons", type=int, nargs="+", default=[8])
    ap.add_argument("--solvers", nargs="+", default=["sqp_qrqp"], choices=NMPC_SOLVERS)
    ap.add_argument("--hessians", nargs="+", default=["exact"], choices=NMPC_HESSIANS,
                    help="SQP Hessians to run (ignored by ipopt)")
    ap.add_argument("--v-max", type=float, nargs="*", default=[2.0, 0.8],
                    help="wheel-speed bounds (m/s) to run both controllers at, besides unbounded")
    ap.add_argument("--offsets", type=int, default=0,
                    help="also start from this many random offsets of q(0) (std 0.2 m, 0.2 m, "
                         "0.6 rad, seed 0); MSEs are then means over all starts and solve "
                         "statistics pool all solves")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    plant, ref, q0 = _lemniscate_setup(args.steps)
    g = np.random.default_rng(0)
    starts = [q0] + [q0 + torch.as_tensor(g.normal(0.0, 1.0, 3) * [0.2, 0.2, 0.6])
                     for _ in range(args.offsets)]

    def report(label, make):
        walls, cpus, mses, peak, fails, step = [], [], [], 0.0, 0, []
        for s0 in starts:
            tr = make()
            ep, m = _run(tr, plant, ref, s0)
            mses.append(m["mse"])
            peak = max(peak, float(np.abs(ep.u).max()))
            fails += int(tr.failures)
            step.append(ep.compute_time_s / len(ep.u))
            walls += getattr(tr, "solve_times", [])
            cpus += getattr(tr, "solve_cpu_times", [])
        line = (f"{label:<40} mse={np.mean(mses):.4e} max|u|={peak:.3f} "
                f"act_ms={1e3 * np.mean(step):.3f}")
        if walls:
            w, c = np.asarray(walls) * 1e3, np.asarray(cpus) * 1e3
            line += (f" solve_ms wall median={np.median(w):.3f} p95={np.percentile(w, 95):.3f}"
                     f" max={w.max():.2f} | cpu median={np.median(c):.3f}"
                     f" p95={np.percentile(c, 95):.3f} failures={fails}/{len(w)}")
        print(line, flush=True)

    report("feedforward only", lambda: Kanayama(K_x=0.0, K_theta=0.0))
    for vm in [None, *args.v_max]:
        report(f"kanayama v_max={vm}", lambda: Kanayama(v_max=vm))
        for s in args.solvers:
            for hs in (["exact"] if s == "ipopt" else args.hessians):
                for h in args.horizons:
                    tag = s if s == "ipopt" else f"{s}/{hs}"
                    report(f"nmpc {tag} H={h} v_max={vm}",
                           lambda: NMPC(horizon=h, v_max=vm, solver=s, hessian=hs))


if __name__ == "__main__":
    main()
