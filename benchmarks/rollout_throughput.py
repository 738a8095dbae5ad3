"""Rollout throughput: closed loop (frozen predictor beside each robot + MLP controller +
unicycle), no gradients, R robots over N steps, in robot-steps per second.

    python benchmarks/rollout_throughput.py [--robots 16384] [--steps 100] [--repeats 5]
                                            [--threads 1] [--quick] [--out <json>]

Sides, interleaved in one process (one warm-up each, then --repeats alternating runs):
  eager  the plain loop: ``controller(controller.features(...))``, ``predictor.step``,
         ``plant.step`` per step, float64 under torch.no_grad (the modules as they are)
  fast   :func:`mobile_nn.control.fast_closed_loop`: float32, inference_mode, the
         scripted feature-major loop on preallocated buffers, the scalings, reference
         terms and layers folded into per-step weight matrices (~20 ops per step)
--threads sets torch's intra-op threads for both sides (recorded as "threads").
Models: the default config's predictor and controller at their seed-0 initial weights (the
throughput does not depend on the weight values); the lemniscate reference; start poses
spread around q(0). value = fast robot-steps/s; target >= 20e6.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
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


def eager(pred, ctrl, robot, ref, q0):
    import torch

    n = ref.n_steps
    qe = ref.q_ext
    with torch.no_grad():
        q = q0
        u_prev = q0.new_zeros(q0.shape[:-1] + (2,))
        state = pred.initial_state(q0.shape[:-1])
        qs, us, qms = [q], [], []
        for k in range(n):
            u = ctrl(ctrl.features(q, qe[k + 1], qe[k + 2], u_prev))
            qm, state = pred.step(u, q, state)
            q = robot.step(q, u)
            qs.append(q)
            us.append(u)
            qms.append(qm)
            u_prev = u
        return torch.stack(qs, -2), torch.stack(us, -2), torch.stack(qms, -2)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    import torch

    from mobile_nn.control import fast_closed_loop

    if a.quick:
        a.robots, a.steps, a.repeats = 256, 10, 1
    torch.set_num_threads(a.threads)
    info = machine()
    pred, ctrl, robot, ref, q0 = build(a.robots, a.steps)
    sides = {"eager": lambda: eager(pred, ctrl, robot, ref, q0),
             "fast": lambda: fast_closed_loop(ctrl, pred, robot, ref, q0)}
    out = {k: f() for k, f in sides.items()}  # warm-up (and the scripted loop's profiling runs)
    out = {k: f() for k, f in sides.items()}
    err = max(float((out["fast"][i].double() - out["eager"][i]).abs().max()) for i in range(3))
    raw = {k: [] for k in sides}
    for r in range(a.repeats):
        for k in (("eager", "fast") if r % 2 == 0 else ("fast", "eager")):
            t = time.perf_counter()
            sides[k]()
            raw[k].append(time.perf_counter() - t)
    work = a.robots * a.steps
    thr = {k: work / median(v) for k, v in raw.items()}
    res = {"value": thr["fast"], "unit": "robot-steps/s", "target": TARGET, "meets": bool(thr["fast"] >= TARGET),
           "eager_robot_steps_per_s": thr["eager"], "speedup_vs_eager": thr["fast"] / thr["eager"],
           "raw_s": raw, "median_s": {k: median(v) for k, v in raw.items()},
           "robots": a.robots, "steps": a.steps, "repeats": a.repeats, "threads": a.threads,
           "max_abs_diff_fast_vs_eager": err, "quick": a.quick,
           "command": "python benchmarks/rollout_throughput.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": info}
    path = write_result("rollout_throughput", res, a.out)
    print(table([(k, f"{median(raw[k]) * 1e3:.1f}", f"{thr[k] / 1e6:.2f}") for k in sides],
                ("side", "median ms", "M robot-steps/s")))
    print(f"value {thr['fast'] / 1e6:.2f} M/s (target >= {TARGET / 1e6:.0f} M/s) meets={res['meets']}; "
          f"max |fast - eager| = {err:.2e} -> {path}")
    return res


if __name__ == "__main__":
    main()
