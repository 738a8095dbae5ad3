"""Measure the issue targets with the project's own commands and print a table.

    python scripts/check_targets.py [--out outputs/targets] [--seeds 0 1 2] [--only train,adapt,mixed,mismatch]

Every number comes from a run of scripts/train.py or scripts/evaluate.py (subprocesses,
default configs), whose run dirs are kept under --out; results go to targets.json and
targets.md there. A run dir that already holds a metrics.json is reused, and says so: its
numbers (timings included) are those of the run that wrote it, so pass a new --out to
measure again.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _run(script: str, out: Path, *overrides: str) -> dict:
    if (out / "metrics.json").is_file():  # reuse a finished run
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime((out / "metrics.json").stat().st_mtime))
        print(f"  {script} {' '.join(overrides)}  (reused: {out}, finished {when})", flush=True)
        return json.loads((out / "metrics.json").read_text())
    cmd = [sys.executable, str(REPO / "scripts" / script), *overrides, f"hydra.run.dir={out}", "progress=false"]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: {' '.join(cmd)} failed: {proc.stderr.strip().splitlines()[-1:]}")
    print(f"  {script} {' '.join(overrides)}  ({time.perf_counter() - t:.0f}s)", flush=True)
    return json.loads((out / "metrics.json").read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(REPO / "outputs" / "targets"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--only", default="train,adapt,mixed,mismatch")
    a = ap.parse_args(argv)
    out = Path(a.out)
    only = set(a.only.split(","))
    rows = []

    def row(target, measured, ok, cmd):
        rows.append({"target": target, "measured": measured, "meets": bool(ok), "command": cmd})
        print(f"{'PASS' if ok else 'FAIL'}  {target}: {measured}", flush=True)

    base = out / f"train_seed{a.seeds[0]}"
    if "train" in only:
        for s in a.seeds:
            m = _run("train.py", out / f"train_seed{s}", f"seed={s}")
            row(f"default, seed {s}: tracking.mse <= 0.0031", f"{m['tracking.mse']:.3g}",
                m["tracking.mse"] <= 0.0031, f"python scripts/train.py seed={s}")
            row(f"default, seed {s}: predictor.series_parallel_mse <= 0.0005",
                f"{m['predictor.series_parallel_mse']:.3g}", m["predictor.series_parallel_mse"] <= 5e-4,
                f"python scripts/train.py seed={s}")
            row(f"default, seed {s}: timing_s.total < 60 s", f"{m['timing_s.total']:.1f} s",
                m["timing_s.total"] < 60, f"python scripts/train.py seed={s}")
    if "adapt" in only:
        _run("train.py", base, f"seed={a.seeds[0]}")
        m = _run("evaluate.py", out / "eval_adapt", f"run={base}", "scenario.periods=3", "controller.adapt=true")
        f = m["tracking.final_period_position_rmse"]
        row("lemniscate, 3 periods, adapt: final-period position RMSE < 0.005 m", f"{f:.4f} m "
            f"(per period {[round(x, 4) for x in m['tracking.per_period_position_rmse']]})", f < 0.005,
            "python scripts/evaluate.py run=<train run> scenario.periods=3 controller.adapt=true")
    if "mismatch" in only:
        _run("train.py", base, f"seed={a.seeds[0]}")
        m = _run("evaluate.py", out / "eval_mismatch_adapt", f"run={base}", "scenario=mismatch",
                 "scenario.periods=3", "controller.adapt=true")
        per = m["tracking.per_period_position_rmse"]
        row("10% mismatch (L, right wheel), adapt, 3 periods: last period RMSE <= 0.5 x first",
            f"{per[-1]:.4f} / {per[0]:.4f} = {per[-1] / per[0]:.2f}", per[-1] <= 0.5 * per[0],
            "python scripts/evaluate.py run=<train run> scenario=mismatch scenario.periods=3 controller.adapt=true")
    if "mixed" in only:
        mixed = out / "train_mixed"
        _run("train.py", mixed, "trajectory=mixed", f"seed={a.seeds[0]}")
        for t in ("circle", "figure8", "sinusoid", "rounded_square"):
            m = _run("evaluate.py", out / f"eval_mixed_{t}", f"run={mixed}", f"trajectory={t}")
            f = m["tracking.final_period_position_rmse"]
            row(f"trained on trajectory=mixed, evaluated on {t}: final-period position RMSE < 0.02 m",
                f"{f:.4f} m", f < 0.02, f"python scripts/evaluate.py run=<mixed run> trajectory={t}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "targets.json").write_text(json.dumps(rows, indent=2))
    md = ["| target | measured | meets |", "|---|---|---|"]
    md += [f"| {r['target']} | {r['measured']} | {'yes' if r['meets'] else '**no**'} |" for r in rows]
    (out / "targets.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0 if all(r["meets"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
