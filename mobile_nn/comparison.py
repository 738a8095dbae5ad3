"""Side-by-side comparison: every controller on the same scenarios, same metrics, seeds."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .checkpoint import atomic_write_bytes, write_json
from .evaluation import Episode, episode_metrics, evaluate
from .plotting import new_figure, save_figure
from .robot import Unicycle
from .scenarios import Scenario
from .tracking import TrackingController
from .trajectories import Trajectory

__all__ = ["Case", "compare", "summarise", "write_comparison", "METRICS"]

#: row key -> metrics.json key
METRICS = {"tracking_mse": "tracking.mse", **{k: f"tracking.{k}" for k in (
    "final_period_position_rmse", "position_rmse", "control_effort", "control_smoothness", "step_time_s",
    "failed_solves")}}


@dataclass
class Case:
    """One scenario of the comparison: a trajectory under a set of knobs."""

    name: str
    trajectory: Trajectory
    scenario: Scenario


def compare(controllers: dict[str, Callable[[int, Case], TrackingController]], cases: list[Case],
            seeds: list[int], plant: Unicycle, progress: Callable[[str], None] | None = None):
    """Run every controller on every case for every seed.

    ``controllers`` maps a name to ``factory(seed, case) -> TrackingController`` (a neural
    controller trained with that seed; a classical one, told the case's actuator limit).
    Each case's scenario gets ``seed`` as its noise seed. Returns (rows, episodes) where
    rows are per-run metric dicts and episodes[(controller, case)] is the seed-0 episode."""
    runs, episodes = [], {}
    for case in cases:
        for name, factory in controllers.items():
            for seed in seeds:
                sc = Scenario(**{**case.scenario.__dict__, "seed": int(seed)})
                ep = evaluate(factory(seed, case), plant, case.trajectory, sc)
                m = episode_metrics(ep)
                runs.append({"controller": name, "scenario": case.name, "seed": seed, **m})
                if seed == seeds[0]:
                    episodes[(name, case.name)] = ep
                if progress:
                    progress(f"{case.name:>22s}  {name:>16s}  seed {seed}  mse {m['tracking.mse']:.3g}")
    return runs, episodes


def summarise(runs: list[dict]) -> list[dict]:
    """Mean and std over seeds per (controller, scenario)."""
    rows = []
    for ctrl, scen in dict.fromkeys((r["controller"], r["scenario"]) for r in runs):
        sel = [r for r in runs if r["controller"] == ctrl and r["scenario"] == scen]
        row = {"controller": ctrl, "scenario": scen, "seeds": [r["seed"] for r in sel],
               "status": "ok" if all(r["status"] == "ok" for r in sel) else "diverged"}
        for short, key in METRICS.items():
            v = np.array([float(r[key]) for r in sel])
            row[f"{short}_mean"], row[f"{short}_std"] = float(v.mean()), float(v.std())
        row["per_period_position_rmse_mean"] = np.mean(
            [r["tracking.per_period_position_rmse"] for r in sel], axis=0).tolist()
        rows.append(row)
    return rows


def _fmt(mean, std, digits=3):
    if not math.isfinite(mean):
        return str(mean)
    return f"{mean:.{digits}g} ± {std:.1g}" if std > 0 else f"{mean:.{digits}g}"


def markdown_table(rows: list[dict]) -> str:
    head = ("| scenario | controller | tracking MSE | final-period pos. RMSE (m) | effort | smoothness | "
            "time/step (ms) | failed solves |")
    out = [head, "|" + "---|" * 8]
    for r in rows:
        out.append(f"| {r['scenario']} | {r['controller']} | {_fmt(r['tracking_mse_mean'], r['tracking_mse_std'])} | "
                   f"{_fmt(r['final_period_position_rmse_mean'], r['final_period_position_rmse_std'])} | "
                   f"{r['control_effort_mean']:.3g} | {r['control_smoothness_mean']:.3g} | "
                   f"{1e3 * r['step_time_s_mean']:.3g} | {r['failed_solves_mean']:.3g} |")
    return "\n".join(out) + "\n"


def write_comparison(out_dir: str | Path, rows: list[dict], runs: list[dict],
                     episodes: dict[tuple[str, str], Episode], header: str = "") -> None:
    """comparison.json (rows), comparison_runs.json (every run), comparison.md, figures/."""
    out = Path(out_dir)
    write_json(out / "comparison.json", rows)
    write_json(out / "comparison_runs.json", runs)
    atomic_write_bytes(out / "comparison.md", (header + markdown_table(rows)).encode())
    for s in dict.fromkeys(sc for _, sc in episodes):
        eps = {c: e for (c, s2), e in episodes.items() if s2 == s}
        fig, ax = new_figure(1, 2, figsize=(11, 4.5))
        ref = next(iter(eps.values())).q_ref
        ax[0].plot(ref[:, 0], ref[:, 1], "k--", lw=1.5, label="reference")
        for c, e in eps.items():
            ax[0].plot(e.q[:, 0], e.q[:, 1], lw=1.2, label=c)
            t = np.arange(len(e.u)) * e.Ts
            ax[1].plot(t, e.u[:, 0], lw=1.0, label=f"{c} $V_R$")
            ax[1].plot(t, e.u[:, 1], lw=1.0, ls=":", label=f"{c} $V_L$")
        ax[0].set_aspect("equal", adjustable="datalim")
        ax[0].set_title(f"{s}: paths (first seed)")
        ax[0].legend(fontsize=7)
        ax[1].set(title="applied wheel speeds (solid R, dotted L)", xlabel="time (s)", ylabel="m/s")
        ax[1].legend(fontsize=6, ncol=2)
        fig.tight_layout()
        save_figure(fig, out / "figures" / f"compare_{s}.png")
