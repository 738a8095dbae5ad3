"""Per-step latency of one robot's control step: the eager ``Policy.step`` against the
exported torch.export (.pt2) controller called directly.

    python benchmarks/step_latency.py [run=<run dir>] [steps=10000] [out=<json>] [samples=false]

Without run=, trains an ``experiment=smoke`` run into a temporary directory first. Both
are timed in the same process, interleaved step by step inside one closed loop on the
simulated robot (the eager policy's command drives the plant; the pt2 module gets
the same pose, references and previous command). Timed: ``policy.step(pose, t)`` (pose as
a Python list in, two floats out: what a robot loop calls) and ``module(pose, q_ref1,
q_ref2, u_prev)`` on prepared (1, n) tensors. One intra-op thread. Writes the median of
each, in microseconds, to benchmarks/results/step_latency.json (value = pt2 median),
with percentiles; ``samples=true`` adds every per-step timing (ns) under raw.*.samples_ns.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

TARGET_US = 100.0
WARMUP = 500


def _stats(ns: list[int], samples: bool = False) -> dict:
    a = np.asarray(ns, dtype=np.float64) / 1000.0
    extra = {"samples_ns": [int(v) for v in ns]} if samples else {}
    return extra | {"median_us": float(np.median(a)), "mean_us": float(a.mean()), "p10_us": float(np.percentile(a, 10)),
            "p90_us": float(np.percentile(a, 90)), "p99_us": float(np.percentile(a, 99)),
            "min_us": float(a.min()), "max_us": float(a.max()), "n": int(a.size)}


def _train(run_dir: Path) -> None:
    cmd = [sys.executable, str(REPO / "scripts" / "train.py"), "experiment=smoke", "figures=false",
           "progress=false", f"hydra.run.dir={run_dir}"]
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: training the smoke run failed:\n{proc.stderr[-2000:]}")


def bench(run_dir: Path, steps: int, tmp: Path, samples: bool = False) -> dict:
    from mobile_nn.policy import export_pt2, load_policy
    from mobile_nn.robot import Unicycle

    torch.set_num_threads(1)
    policy = load_policy(run_dir)
    (pt2_path,) = export_pt2(policy, tmp / "policy.pt2", predictor=False)
    module = torch.export.load(pt2_path).module()
    plant = Unicycle(L=policy.L, Ts=policy.Ts)
    dtype = policy.dtype
    q = torch.tensor(policy.start_pose, dtype=dtype)
    policy.reset(q)
    policy._cover(WARMUP + steps + 2)  # sample the reference once, outside the timed loop
    qe = policy.reference.q_ext
    u_prev = torch.zeros(1, 2, dtype=dtype)
    t_eager, t_pt2 = [], []
    mismatch = 0.0
    perf = time.perf_counter_ns
    with torch.no_grad():
        for k in range(WARMUP + steps):
            pose = q.tolist()
            t = k * policy.Ts
            a = perf()
            vr, vl = policy.step(pose, t)
            b = perf()
            pose_t, r1, r2 = q.reshape(1, 3), qe[k + 1:k + 2], qe[k + 2:k + 3]
            c = perf()
            u_pt2 = module(pose_t, r1, r2, u_prev)
            d = perf()
            if k >= WARMUP:
                t_eager.append(b - a)
                t_pt2.append(d - c)
            mismatch = max(mismatch, abs(float(u_pt2[0, 0]) - vr), abs(float(u_pt2[0, 1]) - vl))
            u = torch.tensor([vr, vl], dtype=dtype)
            u_prev = u.reshape(1, 2)
            q = plant.step(q, u)
    return {"eager": _stats(t_eager, samples), "pt2": _stats(t_pt2, samples),
            "max_abs_command_difference": mismatch}


def main(argv) -> int:
    args = {}
    for a in argv:
        k, eq, v = a.partition("=")
        if not eq or k not in ("run", "steps", "out", "samples"):
            print(f"error: arguments are run=<dir> steps=<n> out=<json> samples=true|false, got {a!r}",
                  file=sys.stderr)
            return 2
        args[k] = v
    try:
        steps = int(args.get("steps", 10000))
        if steps < 1:
            raise ValueError
    except ValueError:
        print(f"error: steps must be a positive integer, got {args.get('steps')!r}", file=sys.stderr)
        return 2
    samples = args.get("samples", "false").lower()
    if samples not in ("true", "false"):
        print(f"error: samples must be true or false, got {samples!r}", file=sys.stderr)
        return 2
    out = Path(args.get("out", REPO / "benchmarks" / "results" / "step_latency.json"))
    load_before = os.getloadavg()[0]  # other processes on the machine skew the timings
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run_dir = Path(args["run"]) if "run" in args else tmp / "run"
        if "run" not in args:
            _train(run_dir)
        raw = bench(run_dir, steps, tmp, samples == "true")
    value = raw["pt2"]["median_us"]
    result = {
        "benchmark": "per-step control latency, one robot (median of interleaved steps)",
        "value": value,
        "unit": "us",
        "target": TARGET_US,
        "meets": bool(value < TARGET_US),
        "eager_median_us": raw["eager"]["median_us"],
        "steps": steps,
        "raw": raw,
        "run": args.get("run", "experiment=smoke (temporary)"),
        "environment": {"python": platform.python_version(), "torch": torch.__version__,
                        "machine": platform.machine(), "threads": 1, "cpu_count": os.cpu_count(),
                        "load_average_1min_before": load_before, "load_average_1min_after": os.getloadavg()[0]},
    }
    from mobile_nn.checkpoint import write_json

    write_json(out, result)
    print(json.dumps({k: result[k] for k in ("value", "unit", "target", "meets", "eager_median_us")}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
