"""Trade-off of the H-step predictive loss: training time vs tracking error.

    python benchmarks/horizon_tradeoff.py [--horizons 1 2 3 5] [--seed 0] [--jacobian predictor]

Trains the default config with controller.horizon=H (the learned predictor as the model,
unless --jacobian plant) and writes benchmarks/results/horizon_tradeoff.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizons", type=int, nargs="+", default=[1, 2, 3, 5])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jacobian", default="predictor", choices=["predictor", "plant"])
    ap.add_argument("--extra", nargs="*", default=[], help="more overrides, e.g. controller.epochs=50")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "horizon_tradeoff.json"))
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for H in a.horizons:
            run = Path(tmp) / f"H{H}"
            cmd = [sys.executable, str(REPO / "scripts" / "train.py"), f"controller.horizon={H}", f"seed={a.seed}",
                   f"jacobian={a.jacobian}", "figures=false", "progress=false", f"hydra.run.dir={run}", *a.extra]
            subprocess.run(cmd, cwd=REPO, check=True, capture_output=True)
            m = json.loads((run / "metrics.json").read_text())
            rows.append({"horizon": H, "tracking_mse": m["tracking.mse"], "controller_train_s": m["timing_s.controller"],
                         "total_s": m["timing_s.total"], "best_epoch": m["controller.best_epoch"]})
            print(f"H={H:2d}  tracking.mse {m['tracking.mse']:.3e}  controller training {m['timing_s.controller']:6.1f} s"
                  f"  (best epoch {m['controller.best_epoch']})", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"seed": a.seed, "jacobian": a.jacobian, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
