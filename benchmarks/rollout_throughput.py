"""Rollout throughput: closed loop (frozen predictor beside each robot + MLP controller +
unicycle), no gradients, R robots over N steps, in robot-steps per second.

    python benchmarks/rollout_throughput.py [--robots 16384] [--steps 100] [--repeats 5]
                                            [--threads 1] [--quick] [--profile] [--out <json>]

Sides, interleaved in one process (one warm-up each, then --repeats alternating runs),
both :func:`mobile_nn.control.rollout`, the closed loop that training, evaluation and
populations run, under inference mode, with the predictor beside each robot:
  float64  the models as trained by default (dtype=float64)
  float32  the same models and loop in float32 (what a run with dtype=float32 trains)
--threads sets torch's intra-op threads for both sides (recorded as "threads").
Models: the default config's predictor and controller at their seed-0 initial weights (the
throughput does not depend on the weight values); the lemniscate reference; start poses
spread around q(0). value = the faster side's robot-steps/s; target >= 20e6.
The process runs under the memory settings of the entry points (scripts/_console.py's
reuse_freed_memory), as a rollout inside a training run does.
--profile: also print the top ops of one float32 rollout under torch.profiler (where the
time goes), and record them as "profile" in the JSON.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import _console  # noqa: E402
from _common import REPO, machine, median, table, write_result  # noqa: E402

TARGET = 20e6


def build(robots: int, steps: int):
    import torch
    from hydra import compose, initialize_config_dir

    from mobile_nn.app import build_parts
    from mobile_nn.pipeline import seed_generators
    from mobile_nn.scaling import Scaling

    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("config")
    parts = build_parts(cfg)
    exc, robot = parts.excitation, parts.robot
    sc = Scaling.from_design(exc.u_range, exc.box, robot.Ts, robot.L)
    g = seed_generators(0, 4)
    pred = parts.make_predictor(scaling=sc, generator=g[2], dtype=torch.float64)
    ctrl = parts.make_controller(scaling=sc, generator=g[3], dtype=torch.float64)
    ref = parts.trajectory.reference(steps, robot.Ts, lookahead=8)
    gen = torch.Generator().manual_seed(0)
    q0 = torch.tensor(parts.trajectory.start_pose(), dtype=torch.float64) + \
        torch.randn((robots, 3), generator=gen, dtype=torch.float64) * torch.tensor([0.1, 0.1, 0.3],
                                                                                   dtype=torch.float64)
    return pred, ctrl, robot, ref, q0


def run(pred, ctrl, robot, ref, q0):
    import torch

    from mobile_nn.control import rollout

    with torch.inference_mode():
        return rollout(ctrl, robot, ref.q_ext.to(q0.dtype), q0, ref.n_steps, predictor=pred)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    import copy

    import torch

    if a.quick:
        a.robots, a.steps, a.repeats = 256, 10, 1
    torch.set_num_threads(a.threads)
    info = machine()
    pred, ctrl, robot, ref, q0 = build(a.robots, a.steps)
    p32, c32 = copy.deepcopy(pred).float(), copy.deepcopy(ctrl).float()
    sides = {"float64": lambda: run(pred, ctrl, robot, ref, q0),
             "float32": lambda: run(p32, c32, robot, ref, q0.float())}
    out = {k: f() for k, f in sides.items()}  # warm-up
    err = max(float((getattr(out["float32"], f).double() - getattr(out["float64"], f)).abs().max())
              for f in ("q", "u", "q_m"))
    raw = {k: [] for k in sides}
    for r in range(a.repeats):
        for k in (("float64", "float32") if r % 2 == 0 else ("float32", "float64")):
            t = time.perf_counter()
            sides[k]()
            raw[k].append(time.perf_counter() - t)
    work = a.robots * a.steps
    thr = {k: work / median(v) for k, v in raw.items()}
    best = max(thr, key=thr.get)
    res = {"value": thr[best], "unit": "robot-steps/s", "target": TARGET, "meets": bool(thr[best] >= TARGET),
           "best_side": best, "robot_steps_per_s": thr,
           "raw_s": raw, "median_s": {k: median(v) for k, v in raw.items()},
           "robots": a.robots, "steps": a.steps, "repeats": a.repeats, "threads": a.threads,
           "max_abs_diff_float32_vs_float64": err, "quick": a.quick,
           "malloc_env": {k: os.environ.get(k) for k in _console.MALLOC_ENV},
           "command": "python benchmarks/rollout_throughput.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": info}
    if a.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            sides["float32"]()
        events = prof.key_averages()
        total = sum(e.self_cpu_time_total for e in events)
        ops = sorted(events, key=lambda e: -e.self_cpu_time_total)[:8]
        res["profile"] = [{"op": e.key, "calls": e.count, "self_share": e.self_cpu_time_total / total,
                           "self_us_per_call": e.self_cpu_time_total / e.count} for e in ops]
        print(table([(o["op"], str(o["calls"]), f"{100 * o['self_share']:.1f} %", f"{o['self_us_per_call']:.0f}")
                     for o in res["profile"]], ("op (float32 rollout)", "calls", "self CPU", "us/call")))
    path = write_result("rollout_throughput", res, a.out)
    print(table([(k, f"{median(raw[k]) * 1e3:.1f}", f"{thr[k] / 1e6:.2f}") for k in sides],
                ("side", "median ms", "M robot-steps/s")))
    print(f"value {thr[best] / 1e6:.2f} M/s ({best}; target >= {TARGET / 1e6:.0f} M/s) meets={res['meets']}; "
          f"max |float32 - float64| = {err:.2e} -> {path}")
    return res


if __name__ == "__main__":
    _console.reuse_freed_memory()  # before torch is imported: it restarts the process
    main()
