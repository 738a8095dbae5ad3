"""A training run as a whole: identification, controller training, evaluation, outputs.

Knows files, knows no Hydra: the entry point hands it built parts, a typed
:class:`~mobile_nn.config.RunConfig` and the output directory. A population is this run,
batched: member i is built exactly as the single run with seed ``seed + i``, the members'
tensors are stacked (:class:`~mobile_nn.members.Members`) and the trainers run under ``vmap``.
"""
from __future__ import annotations

import dataclasses
import functools
import io
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from . import plotting
from .checkpoint import StageCheckpoint, atomic_write_bytes, checkpoint_payload, save_checkpoint, save_npz, write_json
from .config import RunConfig
from .control import Rollout, rollout, train_controller
from .errors import Diverged
from .identification import StageResult, h_step_mse, pose_sq_error, predictor_mse, train_predictor
from .members import Members, call
from .metrics import tracking_metrics
from .models.base import Controller, Predictor
from .optim import StageConfig
from .robot import Unicycle, body_to_wheels
from .scaling import Scaling
from .signals import ExcitationData, HybridPRBS
from .tb import Logger
from .trajectories import Reference, Trajectory

__all__ = ["Parts", "run_training", "seed_generators", "PAPER"]

#: The paper's reported figures (section 4).
PAPER = {"predictor.series_parallel_mse": 5e-4, "predictor.parallel_mse": 7.3e-6, "controller.train_mse": 3.1e-3}


@dataclass
class Parts:
    """Objects a run is built from (the entry point instantiates them from the config)."""

    robot: Unicycle
    excitation: HybridPRBS
    trajectory: Trajectory
    make_predictor: Callable[..., Predictor]
    make_controller: Callable[..., Controller]


@dataclass
class Member:
    """What one seed's run is built from, before any training."""

    seed: int
    data: ExcitationData
    validation: ExcitationData
    predictors: list[Predictor]  # the identification's start candidates; the first is the run's
    controllers: list[Controller]  # the controller's start candidates; the first is the run's
    ref_train: Reference
    q0_train: torch.Tensor
    ref: Reference
    q0: torch.Tensor


def seed_generators(seed: int, n: int) -> list[torch.Generator]:
    """Independent torch generators for each random part of a run (excitation, validation
    data, predictor init, controller init): one part's draws never shift another's."""
    children = np.random.SeedSequence(int(seed)).spawn(n)
    return [torch.Generator().manual_seed(int(c.generate_state(1, dtype=np.uint64)[0] >> 1))
            for c in children]


def build_member(parts: Parts, cfg: RunConfig, seed: int) -> Member:
    """Seed ``seed``'s data and initial networks: the same draws whether it runs alone or
    in a population."""
    g_exc, g_val, g_pred, g_ctrl = seed_generators(seed, 4)
    robot, exc, dtype = parts.robot, parts.excitation, cfg.torch_dtype
    data = exc.generate(robot, g_exc, dtype=dtype)
    val = exc.generate(robot, g_val, n_sequences=cfg.validation_sequences, dtype=dtype)
    scaling = Scaling.from_design(exc.u_range, exc.box, robot.Ts, robot.L, q_data=data.q)
    predictors = [parts.make_predictor(scaling=scaling, generator=g_pred, dtype=dtype) for _ in range(cfg.restarts)]
    new_controller = functools.partial(parts.make_controller, scaling=scaling, generator=g_ctrl, dtype=dtype)
    controllers = [new_controller()]
    traj, cc = parts.trajectory, cfg.controller
    if hasattr(traj, "batch"):
        # a random draw of references, one per training robot; evaluate on the first
        ref_train, q0_train, ref = traj.batch(robot.Ts, run_seed=seed, dtype=dtype)
        q0 = q0_train[0]
    else:
        n_steps = int(round(cc.train_periods * traj.period / robot.Ts))
        ref = ref_train = traj.reference(n_steps, robot.Ts, lookahead=max(8, cc.horizon + 2), dtype=dtype)
        q0 = q0_train = torch.tensor(traj.start_pose(), dtype=dtype)
        if cc.train_robots > 1:  # the other robots start off q(0) by Gaussian noise (std per component)
            offsets = torch.randn((cc.train_robots - 1, 3), generator=g_ctrl, dtype=dtype)
            q0_train = torch.cat((q0[None], q0 + offsets * torch.as_tensor(list(cc.start_noise), dtype=dtype)))
    # drawn after the start poses, so that restarts=1 is the run as it was without them
    controllers += [new_controller() for _ in range(cc.restarts - 1)]
    return Member(seed, data, val, predictors, controllers, ref_train, q0_train, ref, q0)


def _stack(xs: list[torch.Tensor], stacked: bool) -> torch.Tensor:
    return torch.stack(xs) if stacked else xs[0]


def _data(ds: list[ExcitationData], stacked: bool) -> ExcitationData:
    return ExcitationData(_stack([d.u for d in ds], stacked), _stack([d.q for d in ds], stacked), ds[0].trials)


def run_training(parts: Parts, cfg: RunConfig, out_dir: str | Path, resume: bool = False) -> dict:
    """Run identification and controller training, evaluate, write every output.

    Each stage writes crash-safe checkpoints under ``out_dir/checkpoints``; ``resume=True``
    loads finished stages and continues an interrupted one. Returns the metrics (also in
    ``out_dir/metrics.json``, ``status`` ok, diverged or error); a population's are member
    0's plus ``population.*`` (see :func:`write_population`)."""
    out = Path(out_dir)
    t_start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    stacked = cfg.population > 1
    logger = Logger(out / "tb")
    timing: dict = {}
    metrics: dict = {"seed": cfg.seed, "status": "ok"}
    per_seed: list[dict] = [{"seed": s, "status": "ok"} for s in cfg.seeds]

    def log(tag: str, values: list[float], step: int) -> None:
        logger.scalar(tag, values[0], step)  # member 0's curve under the single run's tag
        if stacked and all(map(math.isfinite, values)):
            for stat, f in (("mean", np.mean), ("min", np.min), ("max", np.max)):
                logger.scalar(f"population/{tag.split('/', 1)[1]}_{stat}", float(f(values)), step)

    def stage(name: str, members: Members, train) -> StageResult:
        """Run (or, on resume, reload or continue) one training stage."""
        kill = cfg.kill_after
        kill_ep = int(kill.split(":")[1]) if kill and kill.split(":")[0] == name else None
        ck = StageCheckpoint(out / "checkpoints" / f"{name}.pt", cfg.checkpoint_every, resume, kill_ep)
        saved = ck.load()
        if saved is not None and saved.get("done"):
            members.load_state_dict(saved["state_dict"])
            return StageResult(members.n, history=saved["history"], best_epoch=saved["best_epoch"],
                               best_mse=saved["best_mse"], model_history=saved.get("model_history", []))
        t = time.perf_counter()
        res = train(ck)
        timing[name] = time.perf_counter() - t
        ck.save(len(res.history[0]) - 1, members, None, res, done=True)
        return res

    try:
        t = time.perf_counter()
        ms = [build_member(parts, cfg, s) for s in cfg.seeds]
        timing["setup"] = time.perf_counter() - t
        data, val = _data([m.data for m in ms], stacked), _data([m.validation for m in ms], stacked)
        t = time.perf_counter()
        preds = Members(best_starts(ms, cfg) if cfg.restarts > 1 else [m.predictors[0] for m in ms], stacked)
        timing["restarts"] = time.perf_counter() - t

        # ---------------------------------------------------------------- identification
        sp = stage("series_parallel", preds, lambda ck: train_predictor(preds, data, cfg.series_parallel,
                   parallel=False, stage="series_parallel", log=log, progress=cfg.progress, checkpoint=ck))
        stage1 = preds.per_member(predictor_mse(preds, data, parallel=False))
        par = stage("parallel", preds, lambda ck: train_predictor(preds, data, cfg.parallel, parallel=True,
                    stage="parallel", log=log, progress=cfg.progress, checkpoint=ck))
        for i, m in enumerate(predictor_metrics(preds, data, val)):
            per_seed[i].update(m, **{"predictor.series_parallel_mse_stage1": stage1[i]})

        # ---------------------------------------------------------------- controller
        for i, m in enumerate(ms):
            per_seed[i].update(jacobian_metrics(preds.member(i), parts.robot, m.ref))
        before = preds.state_dict()
        cc = cfg.controller
        t = time.perf_counter()  # no controller training: no candidates either
        ctrls = Members(best_controllers(ms, preds, parts.robot, cfg, per_seed) if cc.restarts > 1 and cc.stage.epochs
                        else [m.controllers[0] for m in ms], stacked)
        timing["controller_restarts"] = time.perf_counter() - t
        ctrl = stage("controller", ctrls, lambda ck: fit_controllers(
            ctrls, preds, parts.robot, ms, cfg, cc.stage, log=log, checkpoint=ck))
        if ctrl.target_reached_unix is not None:
            timing["target_reached_unix"] = ctrl.target_reached_unix
        if not all(torch.equal(before[k], v) for k, v in preds.state_dict().items()):
            raise RuntimeError("the predictor changed during controller training; it must stay frozen")

        # ---------------------------------------------------------------- evaluation
        t = time.perf_counter()
        ros = evaluate_controllers(ctrls, preds, parts.robot, ms, ctrl, per_seed)
        timing["evaluation"] = time.perf_counter() - t

        # ---------------------------------------------------------------- outputs
        if stacked:
            write_population(out, cfg.seeds, preds, ctrls, parts.robot, ms, ros, per_seed)
        else:
            save_outputs(out, preds.module, ctrls.module, parts.robot, ms[0].ref, ros[0])
        if cfg.figures:
            t = time.perf_counter()
            figures(out, logger, parts.robot, ms[0].data, ms[0].validation, preds.member(0), sp.history[0], par.history[0],
                    ctrl.history[0], ms[0].ref, ros[0])
            timing["figures"] = time.perf_counter() - t
        metrics.update({k: v for k, v in per_seed[0].items() if k != "seed"})
        if stacked:
            metrics["status"] = "ok" if all(m["status"] == "ok" for m in per_seed) else "diverged"
            metrics.update({"population.size": cfg.population, "population.seeds": cfg.seeds,
                            **summarise(per_seed), "population.per_seed": per_seed})
    except Exception as e:  # what metrics.json records about a run that stopped
        metrics.update({"status": "diverged", "diverged.stage": e.stage, "diverged.step": e.step,
                        "diverged.reason": e.why} if isinstance(e, Diverged)
                       else {"status": "error", "error": f"{type(e).__name__}: {e}"})
        raise
    finally:
        timing["total"] = time.perf_counter() - t_start
        metrics.update({f"timing_s.{k}": v for k, v in timing.items()})
        if "tracking.mse" in metrics:
            prefixes = ("tracking.", "predictor.", "controller.", "population.tracking.")
            shown = {k.replace(".", "/", 1): v for k, v in metrics.items()
                     if k.startswith(prefixes) and isinstance(v, (int, float)) and not isinstance(v, bool)}
            for k, v in shown.items():
                logger.scalar(k, v, 0)
            logger.hparams(cfg.hparams, shown)
        logger.close()
        write_json(out / "metrics.json", metrics)
    return metrics


def best_starts(ms: list[Member], cfg: RunConfig) -> list[Predictor]:
    """Multi-start identification: every member's ``restarts`` candidates train together
    for ``restart_epochs`` series-parallel epochs and each member keeps the one of lowest
    MSE (Levenberg-Marquardt can sit on a plateau for tens of epochs from one start and
    leave it quickly from another)."""
    k = cfg.restarts
    cands = Members([p for m in ms for p in m.predictors], stacked=True)
    data = _data([m.data for m in ms for _ in range(k)], stacked=True)
    stage = dataclasses.replace(cfg.series_parallel, epochs=cfg.restart_epochs)
    train_predictor(cands, data, stage, parallel=False, stage="restarts", progress=cfg.progress)
    mse = predictor_mse(cands, data, parallel=False).reshape(len(ms), k)
    return [cands.member(i * k + int(j)) for i, j in enumerate(mse.argmin(-1))]


def fit_controllers(ctrls: Members, preds: Members, robot: Unicycle, ms: list[Member], cfg: RunConfig,
                    settings: StageConfig, **kw) -> StageResult:
    """:func:`~mobile_nn.control.train_controller` on the members' references and start poses."""
    cc, st = cfg.controller, preds.stacked
    return train_controller(ctrls, preds, robot, _stack([m.ref_train.q_ext for m in ms], st),
                            _stack([m.q0_train for m in ms], st), ms[0].ref_train.n_steps, settings, frame=cc.frame,
                            jacobian=cc.jacobian, progress=cfg.progress, horizon=cc.horizon,
                            smoothness_weight=cc.smoothness_weight, q0_weight=cc.q0_weight, select=cc.select, **kw)


def best_controllers(ms: list[Member], preds: Members, robot: Unicycle, cfg: RunConfig,
                     per_seed: list[dict]) -> list[Controller]:
    """Multi-start controller training: each member's ``controller.restarts`` initial controllers
    train ``controller.restart_epochs`` epochs through its frozen predictor, and it keeps the one
    tracking best (from some draws the least-squares steps settle slowly or in a chattering
    minimum). Candidate j of all members is one batch; adds ``controller.restart_choice``/``_mse``.
    With ``stop_at_mse`` a member keeps its first candidate at the target, and the search ends
    once every member has one (a single run stops where its population member would)."""
    cc, stop = cfg.controller, cfg.controller.stage.stop_at_mse
    settings = dataclasses.replace(cc.stage, epochs=cc.restart_epochs, keep_best=True)
    trained, rows = [], []
    for j in range(cc.restarts):
        trained.append(Members([m.controllers[j] for m in ms], preds.stacked))
        rows.append(fit_controllers(trained[j], preds, robot, ms, cfg, settings, stage=f"restart{j}").best_mse)
        if stop is not None and all(any(r[i] <= stop for r in rows) for i in range(len(ms))):
            break
    mse = torch.tensor(rows, dtype=torch.float64).T.nan_to_num(nan=math.inf)  # (members, candidates)
    at = mse <= (stop if stop is not None else -math.inf)
    pick = torch.where(at.any(-1), at.int().argmax(-1), mse.argmin(-1)).tolist()
    for row, j, v in zip(per_seed, pick, mse.min(-1).values.tolist()):
        row.update({"controller.restart_choice": j, "controller.restart_mse": v})
    return [trained[j].member(i) for i, j in enumerate(pick)]


def predictor_metrics(preds: Members, data: ExcitationData, val: ExcitationData) -> list[dict]:
    """The identified predictors' ``predictor.*`` metrics on their training and validation data."""
    cols = {"predictor.series_parallel_mse": predictor_mse(preds, data, parallel=False),
            "predictor.parallel_mse": predictor_mse(preds, data, parallel=True),
            "predictor.validation_series_parallel_mse": predictor_mse(preds, val, parallel=False),
            "predictor.validation_parallel_mse": predictor_mse(preds, val, parallel=True),
            "predictor.validation_h10_mse": h_step_mse(preds, val, 10)}
    cols = {k: preds.per_member(v) for k, v in cols.items()}
    rows = [{**{k: v[i] for k, v in cols.items()}, "predictor.n_patterns": data.u[..., 0].numel() // preds.n,
             "predictor.excitation_trials": data.trials} for i in range(preds.n)]
    for row, p in zip(rows, map(preds.member, range(preds.n))):
        if hasattr(p, "context_gain"):
            row["predictor.context_gain_max"] = float(p.context_gain().max())
    return rows


def jacobian_metrics(predictor: Predictor, robot: Unicycle, ref: Reference) -> dict:
    """How well the predictor's d q_m / d u, the sensitivity the controller is trained
    through (eq. 38-41), matches the plant's along the reference (poses and wheel speeds):
    ||J_pred - J_plant|| / ||J_plant|| (Frobenius) per step. The one-step MSE does not
    measure this, and a controller trained through a wrong sensitivity goes wrong."""
    n, q = ref.n_steps, ref.q
    u = body_to_wheels(torch.stack((ref.v[:n], ref.omega[:n]), -1), robot.L).to(q.dtype)
    with torch.no_grad():
        _, (q_in, *state) = predictor.record_states(u, q)

    def one(u_k, q_k, *s):  # each prediction depends on its own step's u only
        return predictor.step(u_k, q_k, s)[0]

    J = torch.func.vmap(torch.func.jacrev(one))(u, q_in, *state)
    Jp = robot.jacobian_u(q_in)
    err = (torch.linalg.matrix_norm(J - Jp) / torch.linalg.matrix_norm(Jp)).detach().double()
    return {"predictor.jacobian_rel_error_median": float(err.median()),
            "predictor.jacobian_rel_error_max": float(err.max())}


def evaluate_controllers(ctrls: Members, preds: Members, robot: Unicycle, ms: list[Member], res: StageResult,
                         per_seed: list[dict]) -> list:
    """Each trained controller's closed loop from its q(0), its predictor beside it; adds
    ``controller.*`` and ``tracking.*`` to ``per_seed`` (``status`` diverged when a rollout
    is not finite) and returns the rollouts."""
    stacked, ref = ctrls.stacked, ms[0].ref
    def run(c, p, q_ref, q0):
        ro = rollout(c, robot, q_ref, q0, ref.n_steps, predictor=p)
        return ro.q, ro.u, ro.u_prev, ro.q_m

    with torch.no_grad():
        out = call(run, [ctrls, preds], _stack([m.ref.q_ext for m in ms], stacked), _stack([m.q0 for m in ms], stacked))
    ros = []
    for i, m in enumerate(ms):
        r = Rollout(*(x[i] if stacked else x for x in out))
        ros.append(r)
        row = per_seed[i]
        row.update({"controller.train_mse": float(pose_sq_error(m.ref.q[1:], r.q_m).mean()),
                    "controller.best_epoch": res.best_epoch[i], "controller.epochs": len(res.history[i])})
        tm = tracking_metrics(m.ref.q, r.q, r.u, period_steps=m.ref.period_steps)
        if not tm.pop("finite", True):
            row["status"] = "diverged"
        row.update({f"tracking.{k}": v for k, v in tm.items()})
    return ros


def save_outputs(out: Path, predictor, controller, robot: Unicycle, ref, ro) -> None:
    """predictor.pt, controller.pt and rollout.npz, each written atomically."""
    save_checkpoint(out / "predictor.pt", predictor)
    save_checkpoint(out / "controller.pt", controller)
    save_npz(out / "rollout.npz", t=ref.t.numpy(), q=ro.q.numpy(), q_ref=ref.q.numpy(),
             u=ro.u.numpy(), u_cmd=ro.u.numpy(), q_measured=ro.q.numpy(), Ts=robot.Ts, L=robot.L)


def summarise(per_seed: list[dict]) -> dict:
    """``population.<key>.mean|std|min|max`` (ddof=0) of numeric ``tracking.*``, ``predictor.*``, ``controller.*``."""
    out: dict = {}
    for k in sorted({k for m in per_seed for k in m if k.startswith(("tracking.", "predictor.", "controller."))}):
        vals = [m.get(k) for m in per_seed]
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            a = np.asarray(vals, dtype=np.float64)
            out.update({f"population.{k}.{stat}": float(getattr(a, stat)()) for stat in ("mean", "std", "min", "max")})
    return out


def write_population(out: Path, seeds: list[int], preds: Members, ctrls: Members, robot, ms, ros, per_seed) -> None:
    """A population's files::

        members/<i>/            member i's metrics.json, predictor.pt, controller.pt, rollout.npz
        predictor.pt            member 0's models (what evaluate.py / export.py load)
        controller.pt, rollout.npz
        population_models.pt    {"seeds": [...], "predictor": [payload...], "controller": [...]}
    """
    ps, cs = [preds.member(i) for i in range(preds.n)], [ctrls.member(i) for i in range(ctrls.n)]
    for i in range(preds.n):
        mdir = out / "members" / str(i)
        save_outputs(mdir, ps[i], cs[i], robot, ms[i].ref, ros[i])
        write_json(mdir / "metrics.json", per_seed[i])
    for name in ("predictor.pt", "controller.pt", "rollout.npz"):
        shutil.copyfile(out / "members" / "0" / name, out / name)
    buf = io.BytesIO()
    torch.save({"seeds": seeds, "predictor": [checkpoint_payload(p) for p in ps],
                "controller": [checkpoint_payload(c) for c in cs]}, buf)
    atomic_write_bytes(out / "population_models.pt", buf.getvalue())


def figures(out, logger, robot, data, val, predictor, sp_history, par_history, ctrl_history, ref, ro) -> None:
    """The paper's figures 5-11 for one member (PNGs and TensorBoard), with Fig. 8's free
    run on a held-out sequence beside it."""
    Ts, L = robot.Ts, robot.L
    u0, q0, uv, qv = data.u[0], data.q[0], val.u[0], val.q[0]
    with torch.no_grad():
        sp_pred, _ = predictor.record_states(u0, q0)
        par_pred, _ = predictor.record_states(u0, None, q0=q0[0], parallel=True)
        val_pred, _ = predictor.record_states(uv, None, q0=qv[0], parallel=True)
    figs = {
        "fig05_excitation": plotting.excitation_figure(u0.numpy(), Ts, L),
        "fig06_predictor_series_parallel": plotting.predictor_figure(
            q0.numpy(), sp_pred.numpy(), Ts, "Fig. 6: predictor (series-parallel) vs robot"),
        "fig07_mse": plotting.mse_figure(
            {"series-parallel": sp_history, "parallel": par_history, "controller (tracking)": ctrl_history},
            {"series-parallel": PAPER["predictor.series_parallel_mse"], "parallel": PAPER["predictor.parallel_mse"],
             "controller (tracking)": PAPER["controller.train_mse"]}),
        "fig08_predictor_parallel": plotting.predictor_figure(
            q0.numpy(), par_pred.numpy(), Ts, "Fig. 8: predictor (parallel, free run) vs robot"),
        "fig08_predictor_parallel_heldout": plotting.predictor_figure(
            qv.numpy(), val_pred.numpy(), Ts, "Fig. 8 on held-out data: free run vs robot"),
        "fig09_tracking": plotting.tracking_figure(ref.q.numpy(), ro.q.numpy(), Ts),
        "fig10_controls": plotting.controls_figure(ro.u.numpy(), Ts, L),
        "fig11_errors": plotting.errors_figure(ref.q.numpy(), ro.q.numpy(), Ts),
    }
    for name, fig in figs.items():
        logger.png(f"figures/{name}", plotting.save_figure(fig, out / "figures" / f"{name}.png"))
