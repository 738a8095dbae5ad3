"""Closed-loop evaluation of any tracking controller under a scenario, and its outputs."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import plotting as P
from .animation import animate_episode
from .checkpoint import save_npz, write_json
from .control import closed_loop
from .metrics import tracking_metrics
from .robot import Unicycle
from .scenarios import Scenario
from .tb import Logger
from .tracking import TrackingController
from .trajectories import Reference, Trajectory

__all__ = ["Episode", "run_episode", "evaluate", "write_episode", "episode_metrics"]


@dataclass
class Episode:
    """What one run produced: true poses ``q`` (N+1, 3), the measured ones, the commands
    and the wheel speeds the plant actually integrated, with the true axle length."""

    t: np.ndarray
    q: np.ndarray
    q_ref: np.ndarray
    q_measured: np.ndarray
    u: np.ndarray
    u_cmd: np.ndarray
    Ts: float
    L: float
    period_steps: int
    compute_time_s: float
    failures: int
    controller: str


def run_episode(tracker: TrackingController, plant: Unicycle, ref: Reference, q0: torch.Tensor,
                scenario: Scenario, progress: bool = False) -> Episode:
    """Drive the true plant (the nominal one changed by the scenario) from ``q0`` along
    ``ref`` with ``tracker``; the controller only ever sees measured poses."""
    act = scenario.actuation(plant, q0.shape[:-1], q0.dtype)
    tracker.reset(act.measure(q0), ref)

    def policy(k, q_meas):
        u_cmd = tracker.timed_act(k, q_meas, ref)
        if not torch.isfinite(u_cmd).all():
            raise FloatingPointError(f"controller {tracker.name!r} returned a non-finite command at step {k}")
        return u_cmd

    loop = closed_loop(policy, act.plant, q0, ref.n_steps, apply=act.apply, measure=act.measure,
                       observe=lambda k, q, u, q_next: tracker.observe(k, q, u, q_next, ref),
                       progress=f"evaluate/{tracker.name}" if progress else None)
    st = lambda x: x.detach().numpy()  # noqa: E731
    return Episode(t=ref.t.numpy(), q=st(loop.q), q_ref=ref.q.numpy(), q_measured=st(loop.q_measured),
                   u=st(loop.u), u_cmd=st(loop.u_cmd), Ts=act.plant.Ts, L=act.plant.L, period_steps=ref.period_steps,
                   compute_time_s=tracker.compute_time_s, failures=int(tracker.failures), controller=tracker.name)


def episode_metrics(ep: Episode) -> dict:
    """``tracking.*`` of the applied wheel speeds (and effort and smoothness of the commands)
    and ``status``."""
    q_ref, q = torch.as_tensor(ep.q_ref), torch.as_tensor(ep.q)
    tm = tracking_metrics(q_ref, q, torch.as_tensor(ep.u), period_steps=ep.period_steps)
    finite = tm.pop("finite", True)
    cmd = tracking_metrics(q_ref, q, torch.as_tensor(ep.u_cmd))
    return {**{f"tracking.{k}": v for k, v in tm.items()}, "tracking.command_effort": cmd["control_effort"],
            "tracking.command_smoothness": cmd["control_smoothness"],
            "tracking.step_time_s": ep.compute_time_s / max(1, len(ep.u)), "tracking.failed_solves": ep.failures,
            "status": "ok" if finite else "diverged"}


def evaluate(tracker: TrackingController, plant: Unicycle, trajectory: Trajectory, scenario: Scenario,
             dtype=torch.float64, progress: bool = False) -> Episode:
    """Run ``tracker`` on ``trajectory`` for ``scenario.periods`` periods from the
    trajectory's start pose plus ``scenario.q0_offset``."""
    n = max(1, int(round(scenario.periods * trajectory.period / plant.Ts)))
    ref = trajectory.reference(n, plant.Ts, dtype=dtype)
    q0 = torch.tensor(trajectory.start_pose(), dtype=dtype) + torch.tensor(list(scenario.q0_offset), dtype=dtype)
    return run_episode(tracker, plant, ref, q0, scenario, progress=progress)


def write_episode(out_dir: str | Path, ep: Episode, metrics: dict, logger: Logger | None = None,
                  figures: bool = True, animate: bool = False) -> None:
    """rollout.npz, metrics.json, figures/ (and TensorBoard) for one episode."""
    out = Path(out_dir)
    save_npz(out / "rollout.npz", t=ep.t, q=ep.q, q_ref=ep.q_ref, u=ep.u, u_cmd=ep.u_cmd,
             q_measured=ep.q_measured, Ts=ep.Ts, L=ep.L)
    if figures:
        figs = {"fig09_tracking": P.tracking_figure(ep.q_ref, ep.q, ep.Ts),
                "fig10_controls": P.controls_figure(ep.u, ep.Ts, ep.L),
                "fig11_errors": P.errors_figure(ep.q_ref, ep.q, ep.Ts)}
        if "tracking.per_period_position_rmse" in metrics and len(metrics["tracking.per_period_position_rmse"]) > 1:
            figs["per_period_error"] = P.per_period_figure(metrics["tracking.per_period_position_rmse"])
        for name, fig in figs.items():
            png = P.save_figure(fig, out / "figures" / f"{name}.png")
            if logger is not None:
                logger.png(f"figures/{name}", png)
    if animate:
        animate_episode(ep, out / "rollout.gif")
    if logger is not None:
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                logger.scalar(k.replace(".", "/", 1), float(v), 0)
        for i, v in enumerate(metrics.get("tracking.per_period_position_rmse", [])):
            logger.scalar("tracking/period_position_rmse", v, i + 1)
    write_json(out / "metrics.json", {k: (v if not (isinstance(v, float) and math.isnan(v)) else None)
                                      for k, v in metrics.items()})
