"""Regenerate the figures shown in the README and the docs (docs/figures/) from training runs.

    python scripts/docs_figures.py --run <default training run> --mixed-run <trajectory=mixed run>

Without --run / --mixed-run it trains them first (default config, seed 0) under
outputs/docs/. Every figure is an output of scripts/evaluate.py, scripts/train.py or scripts/compare.py.
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
FIG = REPO / "docs" / "figures"

TRAJECTORIES = ["lemniscate", "circle", "figure8", "sinusoid", "line", "rounded_square", "waypoints"]
KNOBS = {  # name -> evaluate.py overrides (on the default-trained controller, lemniscate)
    "offset": ["scenario.q0_offset=[0.2,-0.2,0.5]"],
    "noise": ["scenario=noise"],
    "disturbance": ["scenario=disturbance"],
    "saturation": ["scenario=saturation"],
    "mismatch_adapt": ["scenario=mismatch", "scenario.periods=3", "controller.adapt=true"],
    "dynamics": ["scenario=dynamics"],
}


def sh(script, out, *args, done="metrics.json"):
    if (out / done).is_file():
        return
    cmd = [sys.executable, str(REPO / "scripts" / script), *args, f"hydra.run.dir={out}", "progress=false"]
    print(" ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, cwd=REPO, check=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None)
    ap.add_argument("--mixed-run", default=None)
    ap.add_argument("--work", default=str(REPO / "outputs" / "docs"))
    a = ap.parse_args(argv)
    work = Path(a.work)
    run = Path(a.run) if a.run else work / "train"
    mixed = Path(a.mixed_run) if a.mixed_run else work / "train_mixed"
    if not a.run:
        sh("train.py", run)
    if not a.mixed_run:
        sh("train.py", mixed, "trajectory=mixed")
    FIG.mkdir(parents=True, exist_ok=True)
    for f in sorted((run / "figures").glob("fig*.png")):
        shutil.copy(f, FIG / f"paper_{f.name}")
    ev = work / "eval_animation"
    sh("evaluate.py", ev, f"run={run}", "animate=true")
    shutil.copy(ev / "rollout.gif", FIG / "lemniscate.gif")
    for t in TRAJECTORIES:
        ev = work / f"eval_traj_{t}"
        sh("evaluate.py", ev, f"run={mixed}", f"trajectory={t}")
        shutil.copy(ev / "figures" / "fig09_tracking.png", FIG / f"trajectory_{t}.png")
    for name, over in KNOBS.items():
        ev = work / f"eval_knob_{name}"
        sh("evaluate.py", ev, f"run={run}", *over)
        src = ev / "figures" / ("per_period_error.png" if name == "mismatch_adapt" else "fig09_tracking.png")
        shutil.copy(src, FIG / f"knob_{name}.png")
    # the preset under the actuator bound, beside the baselines (seed 0 of docs/baselines.md's bound table)
    cmp = work / "compare_saturation"
    sh("compare.py", cmp, "seeds=[0]", "scenarios=[lemniscate_saturation]",
       'train_overrides=["experiment=any_trajectory"]', done="comparison.json")
    shutil.copy(cmp / "figures" / "compare_lemniscate_saturation.png", FIG / "compare_saturation_any_trajectory.png")
    print(f"figures in {FIG}")
    print(tables(work))


EXAMPLES = {
    "lemniscate": "trajectory=lemniscate trajectory.period=12",
    "circle": "trajectory=circle trajectory.radius=0.5 trajectory.period=10 trajectory.direction=-1",
    "figure8": "trajectory=figure8 trajectory.amplitude=0.7",
    "sinusoid": "trajectory=sinusoid trajectory.amplitude=0.3 trajectory.period=8",
    "line": "trajectory=line trajectory.heading=0.3 trajectory.speed=0.4",
    "rounded_square": "trajectory=rounded_square trajectory.side=1.2 trajectory.corner_radius=0.2",
    "waypoints": "trajectory=waypoints 'trajectory.points=[[0,0],[1,0.5],[1.5,-0.5]]' trajectory.speed=0.3",
}
KNOB_EXAMPLES = {
    "offset": "scenario.q0_offset=[0.2,-0.2,0.5]",
    "noise": "scenario.noise_std=[0.01,0.01,0.02]  (scenario=noise)",
    "disturbance": "scenario.disturbance.kind=step scenario.disturbance.value=[0.1,0] scenario.disturbance.time=3  (scenario=disturbance)",
    "saturation": "scenario.v_max=1.0  (scenario=saturation)",
    "mismatch_adapt": "scenario.mismatch.L=0.1 scenario.mismatch.right_wheel=0.1 scenario.periods=3 controller.adapt=true",
    "dynamics": "scenario.dynamics.kind=first_order  (scenario=dynamics; also pd with kd_v, kd_w)",
}


def tables(work: Path) -> str:
    """Markdown tables of the README's evaluation section, from the runs made above."""
    import json

    def m(name):
        return json.loads((work / name / "metrics.json").read_text())

    out = ["| trajectory | parameters you can set (example) | tracking MSE, defaults | position RMSE (m), defaults | "
           "figure (defaults) |", "|---|---|---|---|---|"]
    for t in TRAJECTORIES:
        r = m(f"eval_traj_{t}")
        out.append(f"| `{t}` | `{EXAMPLES[t]}` | {r['tracking.mse']:.2g} | {r['tracking.position_rmse']:.3f} | "
                   f"![{t}](docs/figures/trajectory_{t}.png) |")
    out += ["", "| knob | overrides (the row's run) | tracking MSE | per-period position RMSE (m) | figure |",
            "|---|---|---|---|---|"]
    for k in KNOBS:
        r = m(f"eval_knob_{k}")
        per = ", ".join(f"{x:.3f}" for x in r["tracking.per_period_position_rmse"])
        out.append(f"| {k} | `{KNOB_EXAMPLES[k]}` | {r['tracking.mse']:.2g} | {per} | "
                   f"![{k}](docs/figures/knob_{k}.png) |")
    return "\n".join(out)


if __name__ == "__main__":
    main()
