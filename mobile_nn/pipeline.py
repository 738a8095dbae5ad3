"""A training run as a whole: identification, controller training, evaluation, outputs.

Knows files, knows no Hydra: the entry point hands it built parts, a plain config dict
and the run's output directory.
"""
from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from . import ckernels
from .checkpoint import StageCheckpoint, save_checkpoint, save_npz, write_json
from .control import closed_loop, train_controller
from .errors import Diverged
from .identification import StageResult, pose_sq_error, predictor_mse, train_predictor
from .metrics import tracking_metrics
from .models.base import Controller, Predictor
from .optim import StageConfig
from .robot import Unicycle
from .scaling import Scaling
from .signals import HybridPRBS
from .tb import Logger, flat_hparams
from .trajectories import Trajectory

__all__ = ["Parts", "run_training", "run_single", "seed_generators", "DTYPES", "PAPER"]

DTYPES = {"float64": torch.float64, "float32": torch.float32}

#: The paper's reported figures (section 4).
PAPER = {"predictor.series_parallel_mse": 5e-4, "predictor.parallel_mse": 7.3e-6,
         "controller.train_mse": 3.1e-3}


@dataclass
class Parts:
    """Objects a run is built from (the entry point instantiates them from the config)."""

    robot: Unicycle
    excitation: HybridPRBS
    trajectory: Trajectory
    make_predictor: Callable[..., Predictor]
    make_controller: Callable[..., Controller]


def seed_generators(seed: int, n: int) -> list[torch.Generator]:
    """Independent torch generators for each random part of a run (excitation,
    validation data, predictor init, controller init), so changing one part's draws
    never shifts another's."""
    children = np.random.SeedSequence(int(seed)).spawn(n)
    return [torch.Generator().manual_seed(int(c.generate_state(1, dtype=np.uint64)[0] >> 1))
            for c in children]


def stage_config(d: dict) -> StageConfig:
    keys = StageConfig.__dataclass_fields__.keys()
    return StageConfig(**{k: d[k] for k in keys if k in d})


def run_training(parts: Parts, cfg: dict, out_dir: str | Path, resume: bool = False) -> dict:
    """One training run, or with ``cfg['population'] = N > 1`` a population of N
    independently seeded runs (see :func:`mobile_nn.population.run_population`)."""
    n = int(cfg.get("population", 1) or 1)
    if n < 1:
        raise ValueError(f"population must be an integer >= 1, got {cfg.get('population')!r}")
    if n > 1:
        from .population import run_population

        return run_population(parts, cfg, out_dir, resume=resume)
    return run_single(parts, cfg, out_dir, resume=resume)


def run_single(parts: Parts, cfg: dict, out_dir: str | Path, resume: bool = False) -> dict:
    """Run identification and controller training, evaluate, write every output.

    Each stage writes crash-safe checkpoints under ``out_dir/checkpoints``; with
    ``resume=True`` finished stages are loaded and an interrupted one continues from its
    last checkpoint, giving the same numbers as an uninterrupted run. Returns the metrics
    dict (also written to ``out_dir/metrics.json``, with ``status`` ok, diverged or error).
    """
    out = Path(out_dir)
    t_start = time.perf_counter()
    torch.set_num_threads(int(cfg.get("threads", 1)))
    ckernels.set_mode(cfg.get("kernels", "auto"))
    dtype = DTYPES[cfg.get("dtype", "float64")]
    progress = bool(cfg.get("progress", True))
    g_exc, g_val, g_pred, g_ctrl = seed_generators(cfg["seed"], 4)
    robot = parts.robot
    ident = cfg["identification"]
    ccfg = cfg["controller"]
    every = int((cfg.get("checkpoint") or {}).get("every", 25))
    kill = (cfg.get("debug") or {}).get("kill_after")
    logger = Logger(None)  # the run's own is opened once the first stage's data exist
    timing = {}
    metrics: dict = {"seed": int(cfg["seed"]), "status": "ok"}

    def stage(name, model, train):
        """Run (or, on resume, reload or continue) one training stage."""
        kill_ep = int(kill.split(":")[1]) if kill and kill.split(":")[0] == name else None
        ck = StageCheckpoint(out / "checkpoints" / f"{name}.pt", every, resume, kill_ep)
        saved = ck.load()
        if saved is not None and saved.get("done"):
            model.load_state_dict(saved["state_dict"])
            res = StageResult(history=list(saved["history"]), best_epoch=int(saved["best_epoch"]),
                              best_mse=float(saved["best_mse"]))
            res.model_history = list(saved.get("model_history", []))
            return res
        t = time.perf_counter()
        res = train(ck)
        timing[name] = time.perf_counter() - t
        ck.save(len(res.history) - 1, model, None, res, done=True)
        return res

    try:
        # ---------------------------------------------------------------- identification
        t = time.perf_counter()
        data = parts.excitation.generate(robot, g_exc, dtype=dtype)
        timing["excitation"] = time.perf_counter() - t
        # the validation sequences (their own generator; first needed after identification)
        # and the TensorBoard writer are made on the second core while identification runs
        # (its TorchScript releases the GIL); started after the training data, whose
        # Python-side work they would otherwise slow down
        pool = ThreadPoolExecutor(1, thread_name_prefix="validation-data")
        val_job = pool.submit(parts.excitation.generate, robot, g_val,
                              n_sequences=int(cfg.get("validation_sequences", 1)), dtype=dtype)
        pool.shutdown(wait=False)  # the worker ends with its one job; val_job.result() waits for it
        logger = Logger(out / "tb")
        scaling = Scaling.from_design(parts.excitation.u_range, parts.excitation.box, robot.Ts, robot.L,
                                      q_data=data.q)
        predictor = parts.make_predictor(scaling=scaling, generator=g_pred, dtype=dtype)
        sp = stage("series_parallel", predictor, lambda ck: train_predictor(
            predictor, data, stage_config(ident["series_parallel"]), parallel=False, stage="series_parallel",
            log=logger.scalar, progress=progress, checkpoint=ck))
        metrics["predictor.series_parallel_mse_stage1"] = sp.final_mse if math.isfinite(sp.final_mse) else \
            predictor_mse(predictor, data, parallel=False)
        par = stage("parallel", predictor, lambda ck: train_predictor(
            predictor, data, stage_config(ident["parallel"]), parallel=True, stage="parallel",
            log=logger.scalar, progress=progress, checkpoint=ck))
        metrics.update(predictor_metrics(predictor, data, val_job.result()))

        # ---------------------------------------------------------------- controller
        controller, ref_train, q0_train, ref, q0 = controller_setup(parts, cfg, scaling, g_ctrl, dtype)
        metrics.update(jacobian_metrics(predictor, robot, ref))
        before = {k: v.clone() for k, v in predictor.state_dict().items()}
        ctrl = stage("controller", controller, lambda ck: train_controller(
            controller, predictor, robot, ref_train, q0_train, stage_config(ccfg),
            frame=ccfg.get("frame", "exact"), jacobian=ccfg.get("jacobian", "predictor"),
            log=logger.scalar, progress=progress, checkpoint=ck, horizon=int(ccfg.get("horizon", 1))))
        if getattr(ctrl, "target_reached_unix", None) is not None:
            timing["target_reached_unix"] = ctrl.target_reached_unix
        if not all(torch.equal(before[k], v) for k, v in predictor.state_dict().items()):
            raise RuntimeError("the predictor changed during controller training; it must stay frozen")

        # ---------------------------------------------------------------- evaluation
        t = time.perf_counter()
        em, ro = evaluate_controller(controller, predictor, robot, ref, q0, ctrl)
        metrics.update(em)
        timing["evaluation"] = time.perf_counter() - t

        # ---------------------------------------------------------------- outputs
        save_outputs(out, predictor, controller, robot, ref, ro)
        if cfg.get("figures", True):
            t = time.perf_counter()
            _figures(out, logger, robot, data, predictor, sp, par, ctrl, ref, ro)
            timing["figures"] = time.perf_counter() - t
    except Exception as e:
        metrics.update(failure_metrics(e))
        raise
    finally:
        timing["total"] = time.perf_counter() - t_start
        metrics.update({f"timing_s.{k}": v for k, v in timing.items()})
        if "tracking.mse" in metrics:
            for k, v in metrics.items():
                if k.startswith(("tracking.", "predictor.", "controller.")) and isinstance(v, float):
                    logger.scalar(k.replace(".", "/", 1), v, 0)
            logger.hparams(flat_hparams(_hparam_view(cfg)),
                           {k.replace(".", "/", 1): v for k, v in metrics.items()
                            if k.startswith(("tracking.", "predictor.", "controller."))})
        logger.close()
        write_json(out / "metrics.json", metrics)
    return metrics


def failure_metrics(e: Exception) -> dict:
    """What metrics.json records about a run that stopped with ``e``."""
    if isinstance(e, Diverged):
        return {"status": "diverged", "diverged.stage": e.stage, "diverged.step": e.step, "diverged.reason": e.why}
    return {"status": "error", "error": f"{type(e).__name__}: {e}"}


def predictor_metrics(predictor: Predictor, data, val) -> dict:
    """The identified predictor's ``predictor.*`` metrics on its training and validation data."""
    m = {
        "predictor.series_parallel_mse": predictor_mse(predictor, data, parallel=False),
        "predictor.parallel_mse": predictor_mse(predictor, data, parallel=True),
        "predictor.validation_series_parallel_mse": predictor_mse(predictor, val, parallel=False),
        "predictor.validation_parallel_mse": predictor_mse(predictor, val, parallel=True),
        "predictor.n_patterns": data.n_patterns,
        "predictor.excitation_trials": data.trials,
    }
    if hasattr(predictor, "context_gain"):
        m["predictor.context_gain_max"] = float(predictor.context_gain().max())
    return m


def jacobian_metrics(predictor: Predictor, robot: Unicycle, ref) -> dict:
    """How well the predictor's d q_m / d u, the sensitivity the controller is trained
    through (eq. 38-41), matches the plant's own along the reference: the relative
    Frobenius error ||J_pred - J_plant|| / ||J_plant|| per step, with the predictor driven
    by the reference's wheel speeds from the reference poses. The one-step MSE does not
    measure this, and a controller trained through a wrong sensitivity goes wrong."""
    from .robot import body_to_wheels

    n = ref.n_steps
    q = ref.q
    u = body_to_wheels(torch.stack((ref.v[:n], ref.omega[:n]), -1), robot.L).to(q.dtype)
    _, (q_in, *state) = predictor.record_states(u, q)
    with torch.enable_grad():
        u = u.clone().requires_grad_(True)
        q_m, _ = predictor.step(u, q_in, tuple(state))
        rows = [torch.autograd.grad(q_m[:, i].sum(), u, retain_graph=i < 2)[0] for i in range(3)]
    J = torch.stack(rows, -2)  # each prediction depends on its own step's u only
    Jp = robot.jacobian_u(q_in)
    err = (torch.linalg.matrix_norm(J - Jp) / torch.linalg.matrix_norm(Jp)).double()
    return {"predictor.jacobian_rel_error_median": float(err.median()),
            "predictor.jacobian_rel_error_max": float(err.max())}


def controller_setup(parts: Parts, cfg: dict, scaling: Scaling, g_ctrl: torch.Generator, dtype):
    """The controller at its initial weights and what it trains and is evaluated on:
    (controller, training reference, training start poses, evaluation reference, q(0))."""
    traj, robot, ccfg = parts.trajectory, parts.robot, cfg["controller"]
    controller = parts.make_controller(scaling=scaling, generator=g_ctrl, dtype=dtype)
    if hasattr(traj, "batch"):
        # a random draw of references, one per training robot; evaluate on member 0
        ref_train, q0_train, ref = traj.batch(robot.Ts, run_seed=int(cfg["seed"]), dtype=dtype)
        q0 = q0_train[0]
    else:
        n_steps = int(round(float(ccfg.get("train_periods", 1)) * traj.period / robot.Ts))
        lookahead = max(8, int(ccfg.get("horizon", 1)) + 2)
        ref = ref_train = traj.reference(n_steps, robot.Ts, lookahead=lookahead, dtype=dtype)
        q0 = torch.tensor(traj.start_pose(), dtype=dtype)
        q0_train = _start_poses(q0, int(ccfg.get("train_robots", 1)), ccfg.get("start_noise", [0, 0, 0]),
                                g_ctrl)
    return controller, ref_train, q0_train, ref, q0


def evaluate_controller(controller: Controller, predictor: Predictor, robot: Unicycle, ref, q0, ctrl) -> tuple:
    """The trained controller's closed loop from q(0): (``controller.*`` and ``tracking.*``
    metrics, rollout); ``status`` is set to diverged when the rollout is not finite."""
    ro = closed_loop(controller, robot, ref, q0)
    q_m, _ = predictor.record_states(ro.u, ro.q)
    m: dict = {"controller.train_mse": float(pose_sq_error(ref.q[1:], q_m).mean()),
               "controller.best_epoch": ctrl.best_epoch, "controller.epochs": len(ctrl.history)}
    tm = tracking_metrics(ref.q, ro.q, ro.u, period_steps=ref.period_steps)
    finite = tm.pop("finite", True)
    m.update({f"tracking.{k}": v for k, v in tm.items()})
    if not finite:
        m["status"] = "diverged"
    return m, ro


def save_outputs(out: Path, predictor, controller, robot: Unicycle, ref, ro) -> None:
    """predictor.pt, controller.pt and rollout.npz, each written atomically."""
    save_checkpoint(out / "predictor.pt", predictor)
    save_checkpoint(out / "controller.pt", controller)
    save_npz(out / "rollout.npz", t=ref.t.numpy(), q=ro.q.numpy(), q_ref=ref.q.numpy(),
             u=ro.u.numpy(), u_cmd=ro.u.numpy(), q_measured=ro.q.numpy(), Ts=robot.Ts, L=robot.L)


def _start_poses(q0: torch.Tensor, n: int, noise, gen: torch.Generator) -> torch.Tensor:
    """The nominal start pose, plus n-1 copies offset by Gaussian noise (std per component)."""
    if n <= 1:
        return q0
    std = torch.as_tensor(list(noise), dtype=q0.dtype)
    offsets = torch.randn((n - 1, 3), generator=gen, dtype=q0.dtype) * std
    return torch.cat((q0[None], q0 + offsets), dim=0)


def _hparam_view(cfg: dict) -> dict:
    keep = ("seed", "predictor", "controller", "identification", "excitation", "trajectory", "robot")
    return {k: cfg[k] for k in keep if k in cfg}


def _figures(out, logger, robot, data, predictor, sp, par, ctrl, ref, ro):
    from . import plotting as P

    fig_dir = out / "figures"
    Ts, L = robot.Ts, robot.L
    u0, q0 = data.u[0], data.q[0]
    sp_pred, _ = predictor.record_states(u0, q0)
    par_pred, _ = predictor.record_states(u0, None, q0=q0[0], parallel=True)
    figs = {
        "fig05_excitation": P.excitation_figure(u0.numpy(), Ts, L),
        "fig06_predictor_series_parallel": P.predictor_figure(
            q0.numpy(), sp_pred.numpy(), Ts, "Fig. 6: predictor (series-parallel) vs robot"),
        "fig07_mse": P.mse_figure({"series-parallel": sp.history, "parallel": par.history,
                                   "controller (tracking)": ctrl.history},
                                  {"series-parallel": PAPER["predictor.series_parallel_mse"],
                                   "parallel": PAPER["predictor.parallel_mse"],
                                   "controller (tracking)": PAPER["controller.train_mse"]}),
        "fig08_predictor_parallel": P.predictor_figure(
            q0.numpy(), par_pred.numpy(), Ts, "Fig. 8: predictor (parallel, free run) vs robot"),
        "fig09_tracking": P.tracking_figure(ref.q.numpy(), ro.q.numpy(), Ts),
        "fig10_controls": P.controls_figure(ro.u.numpy(), Ts, L),
        "fig11_errors": P.errors_figure(ref.q.numpy(), ro.q.numpy(), Ts),
    }
    import matplotlib.pyplot as plt

    for name, fig in figs.items():
        P.save_figure(fig, fig_dir / f"{name}.png")
        logger.figure(f"figures/{name}", fig)
        plt.close(fig)
