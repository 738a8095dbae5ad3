"""Sweep throughput: a 16-job grid through the joblib launcher (2 workers) vs the same grid
run sequentially by Hydra's basic launcher, in one command.

    .venv/bin/python benchmarks/sweep_parallel.py [--workers 2] [--keep]

Each sweep is one ``scripts/train.py -m`` subprocess, start-up included: experiment=smoke,
4 controller.smoothness_weight x 4 seed values. The headline ``value`` is joblib/sequential wall time for
the grid as a user would run it (figures on, the default; target <= 0.7); the same ratio
with ``figures=false`` (the lighter jobs the tests use) is reported under ``variants``.
Writes benchmarks/results/sweep_parallel.json. Also checks that every job finished with
status ok and that both launchers give the same objective per job (runs are seeded).

Other processes on the machine compete for the cores: the 1-minute load average and a
pure-CPU calibration ratio (two processes vs one after the other) before and after are
recorded with the result, to tell a slow launcher from a busy machine.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TRAIN = REPO / "scripts" / "train.py"
RESULT = REPO / "benchmarks" / "results" / "sweep_parallel.json"
TARGET = 0.7
GRID = ["controller.smoothness_weight=0.001,0.003,0.01,0.03", "seed=0,1,2,3"]
FIXED = ["experiment=smoke", "progress=false"]
VARIANTS = {"default": [], "figures=false": ["figures=false"]}  # the first is the headline


def run_sweep(sweep_dir: Path, extra: list[str], launcher: list[str]) -> float:
    cmd = [sys.executable, str(TRAIN), "-m", *FIXED, *extra, *GRID, *launcher, f"hydra.sweep.dir={sweep_dir}"]
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"sweep failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr[-3000:]}")
    return wall


def job_results(sweep_dir: Path) -> dict[str, dict]:
    """Per job: its overrides (as the key) -> status, tracking.mse and in-job time."""
    out = {}
    for m in sorted(sweep_dir.glob("*/metrics.json")):
        over = (m.parent / ".hydra" / "overrides.yaml").read_text()
        metrics = json.loads(m.read_text())
        out[over] = {"status": metrics.get("status"), "mse": metrics.get("tracking.mse"),
                     "job_s": metrics.get("timing_s.total", 0.0)}
    return out


def _burn(n: int) -> int:
    s = 0
    for i in range(n):
        s += i
    return s


def cpu_calibration(workers: int, n: int = 20_000_000) -> float:
    """The same ratio for pure CPU work (no start-up, no I/O): how much parallel capacity the
    machine had right now. About 1/workers on idle cores, about 1 when they are all busy."""
    import multiprocessing as mp

    t = time.perf_counter()
    for _ in range(workers):
        _burn(n)
    seq = time.perf_counter() - t
    with mp.get_context("spawn").Pool(workers) as pool:
        t = time.perf_counter()
        pool.map(_burn, [n] * workers)
        par = time.perf_counter() - t
    return par / seq


def measure(tmp: Path, name: str, extra: list[str], workers: int, n_jobs: int) -> dict:
    safe = "".join(c if c.isalnum() else "_" for c in name)  # '=' would break the override
    seq_dir, par_dir = tmp / f"{safe}-sequential", tmp / f"{safe}-joblib"
    print(f"[{name}] {n_jobs} jobs sequentially (basic launcher) ...", flush=True)
    t_seq = run_sweep(seq_dir, extra, ["hydra/launcher=basic"])
    print(f"  {t_seq:.2f} s\n[{name}] {n_jobs} jobs, hydra/launcher=joblib, {workers} workers ...", flush=True)
    t_par = run_sweep(par_dir, extra, ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={workers}"])
    print(f"  {t_par:.2f} s, ratio {t_par / t_seq:.3f}", flush=True)
    seq, par = job_results(seq_dir), job_results(par_dir)
    all_ok = len(seq) == len(par) == n_jobs and all(r["status"] == "ok" for r in (*seq.values(), *par.values()))
    identical = seq.keys() == par.keys() and all(seq[k]["mse"] == par[k]["mse"] for k in seq)
    return {"ratio": round(t_par / t_seq, 4), "sequential_s": round(t_seq, 3), "joblib_s": round(t_par, 3),
            "mean_job_s_sequential": round(sum(r["job_s"] for r in seq.values()) / max(len(seq), 1), 3),
            "mean_job_s_joblib": round(sum(r["job_s"] for r in par.values()) / max(len(par), 1), 3),
            "all_jobs_ok": all_ok, "results_identical": identical, "overrides": FIXED + extra + GRID}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", action="store_true", help="keep the sweep dirs (printed)")
    args = ap.parse_args()
    try:
        import hydra_plugins.hydra_joblib_launcher  # noqa: F401
    except ImportError:
        sys.exit("hydra-joblib-launcher is not installed: pip install 'mobile-nn[joblib]'")

    n_jobs = 1
    for g in GRID:
        n_jobs *= len(g.split("=", 1)[1].split(","))
    tmp = Path(tempfile.mkdtemp(prefix="sweep_parallel_"))
    load_before = os.getloadavg()[0]
    calib_before = cpu_calibration(args.workers)
    print(f"CPU calibration ratio ({args.workers} processes / sequential): {calib_before:.2f}", flush=True)
    try:
        variants = {name: measure(tmp, name, extra, args.workers, n_jobs) for name, extra in VARIANTS.items()}
    finally:
        if args.keep:
            print(f"sweep dirs kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    head = variants[next(iter(VARIANTS))]
    result = {
        "name": "sweep_parallel",
        "value": head["ratio"],
        "unit": f"wall-time ratio, joblib ({args.workers} workers) / sequential, {n_jobs}-job sweep",
        "target": TARGET,
        "meets": bool(head["ratio"] <= TARGET and head["all_jobs_ok"]),
        "timings_s": {"sequential": head["sequential_s"], "joblib": head["joblib_s"],
                      "mean_job_sequential": head["mean_job_s_sequential"],
                      "mean_job_joblib": head["mean_job_s_joblib"]},
        "n_jobs": n_jobs,
        "workers": args.workers,
        "all_jobs_ok": head["all_jobs_ok"],
        "results_identical": head["results_identical"],
        "grid": head["overrides"],
        "variants": variants,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform(),
                    "load_avg_1min_before": round(load_before, 2),
                    "load_avg_1min_after": round(os.getloadavg()[0], 2),
                    # pure-CPU parallel/sequential ratio before and after the sweeps
                    "cpu_calibration_ratio_before": round(calib_before, 3),
                    "cpu_calibration_ratio_after": round(cpu_calibration(args.workers), 3)},
    }
    RESULT.parent.mkdir(parents=True, exist_ok=True)
    RESULT.write_text(json.dumps(result, indent=2) + "\n")
    for name, v in variants.items():
        print(f"{name}: ratio {v['ratio']:.3f} (sequential {v['sequential_s']:.1f} s, joblib {v['joblib_s']:.1f} s); "
              f"all jobs ok: {v['all_jobs_ok']}; identical results: {v['results_identical']}")
    print(f"value {result['value']:.3f} (target <= {TARGET}): {'meets' if result['meets'] else 'MISSES'}\n"
          f"wrote {RESULT}")


if __name__ == "__main__":
    main()
