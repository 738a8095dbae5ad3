"""A population of independently seeded training runs in one process.

``python scripts/train.py population=N`` trains N predictor + controller pairs, member i
with seed ``cfg.seed + i``, and reports the spread of every metric across the seeds.

For the paper's networks (modified Elman predictor, MLP controller) with the batched
training modes, the members are trained *together*: their parameters are stacked over a
leading member dimension (:mod:`mobile_nn.models.stacked`), each training step is one
batched forward/backward pass for all N, Adam and SGD update the stacked tensors
elementwise, and L-BFGS runs one line search per member in lockstep
(:class:`mobile_nn.lbfgs.BatchedLBFGS`). Every per-member operation is the single run's,
so member i's numbers are those of ``python scripts/train.py seed=<cfg.seed + i>`` bit for
bit (tested). Other configurations (GRU/NARX predictors, per-pattern modes, a random
``mixed`` reference, an unbounded excitation) train the members one after another through
the single-run code: the same numbers, N times the time. ``population.mode`` in
metrics.json says which ran.

Layout of the run dir::

    members/<i>/            member i's metrics.json, predictor.pt, controller.pt, rollout.npz
                            (sequential mode: member i's whole run dir)
    predictor.pt            member 0's models (what evaluate.py / export.py load)
    controller.pt
    rollout.npz
    figures/                member 0's figures
    tb/                     member 0's curves, plus population/* mean, min and max per epoch
    population_models.pt    {"seeds": [...], "predictor": [state_dict...], "controller": [...]}
    metrics.json            member 0's metrics, plus population.size, population.seeds,
                            population.<metric>.mean|std|min|max and population.per_seed

Resume (``resume=<run dir>``): a sequential population reloads finished members and
continues an interrupted one from its stage checkpoints; a batched population writes no
mid-stage checkpoints (one stacked run is short), so it is trained again from the start.
"""
from __future__ import annotations

import io
import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from .checkpoint import atomic_write_bytes, checkpoint_payload, load_checkpoint, write_json
from .errors import Diverged

__all__ = ["run_population", "summarise"]

#: metric prefixes summarised across the population
PREFIXES = ("tracking.", "predictor.", "controller.")


def summarise(per_seed: list[dict]) -> dict:
    """``population.<key>.mean|std|min|max`` for every finite-valued numeric metric that
    starts with one of :data:`PREFIXES` (std is the population std, ddof=0)."""
    out: dict = {}
    keys = sorted({k for m in per_seed for k in m if k.startswith(PREFIXES)})
    for k in keys:
        vals = [m.get(k) for m in per_seed]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            continue
        a = np.asarray(vals, dtype=np.float64)
        out[f"population.{k}.mean"] = float(a.mean())
        out[f"population.{k}.std"] = float(a.std())
        out[f"population.{k}.min"] = float(a.min())
        out[f"population.{k}.max"] = float(a.max())
    return out


def run_population(parts, cfg: dict, out_dir, resume: bool = False) -> dict:
    """Train ``cfg['population']`` members (seeds cfg.seed + i), write the population's
    outputs and return its metrics (see the module docstring)."""
    why = batch_blocker(parts, cfg)
    if why is None:
        return _run_batched(parts, cfg, out_dir)
    return _run_sequential(parts, cfg, out_dir, resume, why)


def batch_blocker(parts, cfg: dict) -> str | None:
    """None if the population can be trained batched, else why not (it then runs the
    members one after another)."""
    ident, ccfg = cfg["identification"], cfg["controller"]
    if parts.excitation.box is None:
        return "an unbounded excitation derives each member's scaling from its own data"
    if hasattr(parts.trajectory, "batch"):
        return "a random reference draw per member (trajectory=mixed)"
    for name in ("series_parallel", "parallel"):
        if ident[name].get("mode", "batched") != "batched":
            return f"identification.{name}.mode={ident[name].get('mode')}"
    if ccfg.get("mode", "batched") != "batched":
        return f"controller.mode={ccfg.get('mode')}"
    if int(ccfg.get("train_robots", 1)) < 2:
        return "controller.train_robots=1"
    if (cfg.get("debug") or {}).get("kill_after"):
        return "debug.kill_after (fault injection needs stage checkpoints)"
    from .models.stacked import stackable
    from .scaling import Scaling

    # the architectures, from throwaway instances (their draws touch no member's generator)
    robot = parts.robot
    sc = Scaling.from_design(parts.excitation.u_range, parts.excitation.box, robot.Ts, robot.L)
    probe = dict(scaling=sc, generator=torch.Generator().manual_seed(0))
    return stackable([parts.make_predictor(**probe)], [parts.make_controller(**probe)])


# --------------------------------------------------------------------------- batched


class _Best:
    """Per-member keep-best snapshots of a stacked module's parameters (the scores and
    epochs are in the members' StageResults)."""

    def __init__(self, module):
        self.module = module
        self.params = {k: v.detach().clone() for k, v in module.named_parameters()}

    @torch.no_grad()
    def take(self, members: list[int]) -> None:
        if members:
            idx = torch.tensor(members)
            for k, v in self.module.named_parameters():
                self.params[k][idx] = v.detach()[idx]

    def state(self, i: int) -> dict:
        return self.module.member_state(i, self.params)


def _record(res, best: _Best, mse: list[float], ep: int, members, keep: bool, stage: str, seeds) -> None:
    """StageResult.record (divergence checks included) for each member in ``members``,
    the keep-best snapshot taken for those that improved."""
    for i in members:
        try:
            res[i].record(mse[i], ep, None, False, stage)
        except Diverged as e:
            raise Diverged(e.stage, e.step, f"{e.why} (population member {i}, seed {seeds[i]})") from None
    if keep:
        best.take([i for i in members if res[i].best_epoch == ep])


def _check_finite(loss, params, stage, ep, seeds, rows=None):
    """Divergence check of every member's loss and gradient, or of the members ``rows``."""
    if rows is None:
        rows = torch.arange(loss.shape[0])
    parts = [loss.detach()[rows].reshape(-1, 1)] + [p.grad[rows].reshape(len(rows), -1) for p in params
                                                    if p.grad is not None]
    ok = torch.isfinite(torch.cat(parts, 1)).all(1)
    if bool(ok.all()):
        return
    i = int(rows[int((~ok).nonzero()[0])])
    raise Diverged(stage, ep, f"non-finite loss or gradient (population member {i}, seed {seeds[i]})")


def _log_epoch(log, tag: str, values: list[float], ep: int, members) -> None:
    if log is None:
        return
    if 0 in members:  # member 0's curve under the single run's tag
        log(tag, values[0], ep)
    vals = [values[i] for i in members if math.isfinite(values[i])]
    if vals:
        name = tag.split("/", 1)[1]
        log(f"population/{name}_mean", float(np.mean(vals)), ep)
        log(f"population/{name}_min", float(np.min(vals)), ep)
        log(f"population/{name}_max", float(np.max(vals)), ep)


def train_predictors(stack, U, Q, cfg, parallel: bool, stage: str, seeds, log=None, progress=True):
    """:func:`mobile_nn.identification.train_predictor` (batched mode) for a stacked
    predictor and stacked data U (P, S, T, 2), Q (P, S, T+1, 3). Returns per-member
    StageResults (final_mse and keep-best restoration are left to the caller, which has
    the single models) and the keep-best snapshots."""
    from .identification import StageResult, chunk_updates, loss_closure, pose_sq_error
    from .optim import lr_at, make_optimizer

    P = stack.P
    res = [StageResult() for _ in range(P)]
    members = list(range(P))
    best = _Best(stack)
    if cfg.epochs == 0:
        return res, best
    params = [p for p in stack.parameters() if p.requires_grad]
    opt = make_optimizer(params, cfg, batched=True)
    q_target = Q[..., 1:, :]

    def loss_fn(u, q_in, state, q_t):  # the single run's, per member
        return loss_closure(stack, params, u, q_in, state, q_t, written=True, members=P)

    bar = tqdm(range(cfg.epochs), desc=f"predictor/{stage} x{P}", disable=not progress, leave=False,
               dynamic_ncols=True)
    for ep in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, ep)
        pred, (q_in, *state) = stack.record_states(U, Q, q0=Q[..., 0, :], parallel=parallel)
        mse = pose_sq_error(q_target, pred).reshape(P, -1).mean(-1).tolist()
        _record(res, best, mse, ep, members, cfg.keep_best, stage, seeds)
        if cfg.optimizer == "lbfgs":
            f = loss_fn(U, q_in, tuple(state), q_target)

            def closure():
                opt.zero_grad(set_to_none=True)
                loss = f()
                _check_finite(loss, params, stage, ep, seeds)
                return loss
            opt.step(closure)
        else:
            chunk_updates(opt, loss_fn, U, q_in, tuple(state), q_target, cfg.updates_per_epoch,
                          lambda loss: _check_finite(loss, params, stage, ep, seeds))
        _log_epoch(log, f"predictor/{stage}_mse", mse, ep, members)
        bar.set_postfix(mse0=f"{mse[0]:.2e}", refresh=False)
    bar.close()
    return res, best


def train_controllers(cstack, pstack, plant, ref, Q0, cfg, frame, jacobian, horizon, seeds, log=None,
                      progress=True, stage="controller"):
    """:func:`mobile_nn.control.train_controller` (batched mode) for a stacked controller
    through a stacked frozen predictor; Q0 (P, R, 3) start poses. A member that reaches
    ``stop_at_mse`` stops (its weights no longer change) while the others go on."""
    from .control import Rollout, _closed_loop_eager, _mlp_unicycle_loop, _predict, _refs, model_loss
    from .identification import StageResult, pose_sq_error
    from .optim import lr_at, make_optimizer

    P = cstack.P
    for p in pstack.parameters():
        p.requires_grad_(False)
    params = list(cstack.parameters())
    opt = make_optimizer(params, cfg, batched=True)
    res = [StageResult() for _ in range(P)]
    for r in res:
        r.model_history = []
    best = _Best(cstack)
    n = ref.n_steps
    qr1, qr2 = _refs(ref, n)
    qe = ref.q_ext
    R = Q0.shape[1]
    active = list(range(P))

    def stop(mse: float) -> bool:
        return cfg.stop_at_mse is not None and mse <= cfg.stop_at_mse

    from .robot import Unicycle

    # the single run's choice (control.closed_loop), so both take the same loop
    fused = (cstack.inputs_kind == "error" and cstack.act_name == "bipolar" and type(plant) is Unicycle
             and Q0.dtype == cstack.V.dtype)
    bar = tqdm(range(cfg.epochs), desc=f"controller/{stage} x{P}", disable=not progress, leave=False,
               dynamic_ncols=True)
    for ep in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, ep)
        with torch.no_grad():
            if fused:
                c = cstack
                ro = Rollout(*_mlp_unicycle_loop(Q0, qr1, qr2 - qr1, c.V, c.Vb, c.W, c.Wb, c.u_centre, c.u_scale,
                                                 c.d_scale2, float(plant.Ts), float(plant.L)))
            else:
                ro = _closed_loop_eager(cstack, plant, qr1, qr2, Q0, n)
        mse = pose_sq_error(qr1, ro.q[:, 0, 1:]).mean(-1).tolist()
        _record(res, best, mse, ep, active, cfg.keep_best, stage, seeds)
        stopping = [i for i in active if stop(mse[i])]
        for i in stopping:  # the weights that scored it, before this epoch's updates
            res[i].model_history.append(float("nan"))
        active = [i for i in active if i not in stopping]
        if not active:
            break
        state = None
        if jacobian == "predictor":
            _, (_, *state) = pstack.record_states(ro.u, ro.q)
        chunks = torch.arange(n).tensor_split(cfg.updates_per_epoch)
        model_sq = [0.0] * P
        frozen = [i for i in range(P) if i not in active]
        fidx = torch.tensor(frozen, dtype=torch.long)
        aidx = torch.tensor(active, dtype=torch.long)
        for idx in chunks:
            q_m = ro.q[..., idx, :]
            up = ro.u_prev[..., idx, :]
            st = None if state is None else tuple(s[..., idx, :] for s in state)
            loss = 0.0
            for j in range(horizon):
                r1, r2 = qe[..., idx + 1 + j, :], qe[..., idx + 2 + j, :]
                u = cstack(cstack.features(q_m, r1, r2, up))
                q_m, st = _predict(pstack, plant, jacobian, u, q_m, st)
                loss = loss + model_loss(r1, q_m, frame).reshape(P, -1).mean(-1)
                if j == 0:
                    q_first = q_m
                up = u
            q_m = q_first
            opt.zero_grad(set_to_none=True)
            loss[aidx].sum().backward()
            _check_finite(loss, params, stage, ep, seeds, rows=aidx)
            if frozen:
                keep = [p.detach()[fidx].clone() for p in params]
            opt.step()
            if frozen:
                with torch.no_grad():
                    for p, k in zip(params, keep):
                        p[fidx] = k
            sq = pose_sq_error(qr1[..., idx, :], q_m.detach()).reshape(P, -1).sum(-1).tolist()
            for i in active:
                model_sq[i] += sq[i]
        model_mse = [m / (n * R) for m in model_sq]
        for i in active:
            res[i].model_history.append(model_mse[i])
        _log_epoch(log, "controller/tracking_mse", mse, ep, active)
        _log_epoch(log, "controller/model_mse", model_mse, ep, active)
        bar.set_postfix(mse0=f"{mse[0]:.2e}", active=len(active), refresh=False)
    bar.close()
    return res, best


def _run_batched(parts, cfg: dict, out_dir) -> dict:
    from .identification import predictor_mse
    from .models.stacked import StackedElman, StackedMLP, stackable
    from .pipeline import (DTYPES, _figures, _hparam_view, controller_setup, evaluate_controller,
                           failure_metrics, jacobian_metrics, predictor_metrics, save_outputs,
                           seed_generators, stage_config)
    from .scaling import Scaling
    from .tb import Logger, flat_hparams

    out = Path(out_dir)
    t_start = time.perf_counter()
    torch.set_num_threads(int(cfg.get("threads", 1)))
    dtype = DTYPES[cfg.get("dtype", "float64")]
    progress = bool(cfg.get("progress", True))
    n = int(cfg["population"])
    seeds = [int(cfg["seed"]) + i for i in range(n)]
    robot, ident, ccfg = parts.robot, cfg["identification"], cfg["controller"]
    timing: dict = {}
    metrics: dict = {"seed": seeds[0], "status": "ok", "population.size": n, "population.seeds": seeds,
                     "population.mode": "batched"}
    logger = Logger(out / "tb")
    per_seed: list[dict] = [{"seed": s, "status": "ok"} for s in seeds]
    try:
        t = time.perf_counter()
        gens = [seed_generators(s, 4) for s in seeds]
        datas = [parts.excitation.generate(robot, g[0], dtype=dtype) for g in gens]
        vals = [parts.excitation.generate(robot, g[1], n_sequences=int(cfg.get("validation_sequences", 1)),
                                          dtype=dtype) for g in gens]
        timing["excitation"] = time.perf_counter() - t
        scaling = Scaling.from_design(parts.excitation.u_range, parts.excitation.box, robot.Ts, robot.L,
                                      q_data=datas[0].q)
        preds = [parts.make_predictor(scaling=scaling, generator=g[2], dtype=dtype) for g in gens]
        U = torch.stack([d.u for d in datas])
        Q = torch.stack([d.q for d in datas])

        def identify(name, parallel):
            t = time.perf_counter()
            stack = StackedElman(preds)
            res, best = train_predictors(stack, U, Q, stage_config(ident[name]), parallel, name, seeds,
                                         log=logger.scalar, progress=progress)
            stack.unstack_into(preds)
            keep = bool(ident[name].get("keep_best", True))
            for i, (p, d) in enumerate(zip(preds, datas)):
                final = predictor_mse(p, d, parallel)
                if keep and res[i].best_epoch >= 0 and final > res[i].best_mse:
                    p.load_state_dict({**p.state_dict(), **best.state(i)})
                    final = predictor_mse(p, d, parallel)
                res[i].final_mse = final
            timing[name] = time.perf_counter() - t
            return res

        sp = identify("series_parallel", False)
        for i in range(n):
            per_seed[i]["predictor.series_parallel_mse_stage1"] = sp[i].final_mse
        par = identify("parallel", True)
        for i in range(n):
            per_seed[i].update(predictor_metrics(preds[i], datas[i], vals[i]))

        t = time.perf_counter()
        setups = [controller_setup(parts, dict(cfg, seed=s), scaling, g[3], dtype) for s, g in zip(seeds, gens)]
        ctrls = [c for c, *_ in setups]
        for i in range(n):
            per_seed[i].update(jacobian_metrics(preds[i], robot, setups[i][3]))
        why = stackable(preds, ctrls)
        if why is not None:
            raise RuntimeError(f"population: {why}")
        ref_train = setups[0][1]
        Q0 = torch.stack([q0t for _, _, q0t, _, _ in setups])
        cstack, pstack = StackedMLP(ctrls), StackedElman(preds)
        before = {k: v.clone() for k, v in pstack.state_dict().items()}
        cres, cbest = train_controllers(cstack, pstack, robot, ref_train, Q0, stage_config(ccfg),
                                        ccfg.get("frame", "exact"), ccfg.get("jacobian", "predictor"),
                                        int(ccfg.get("horizon", 1)), seeds, log=logger.scalar, progress=progress)
        if not all(torch.equal(before[k], v) for k, v in pstack.state_dict().items()):
            raise RuntimeError("the predictors changed during controller training; they must stay frozen")
        cstack.unstack_into(ctrls)
        if stage_config(ccfg).keep_best:
            for i, c in enumerate(ctrls):
                if cres[i].best_epoch >= 0:
                    c.load_state_dict({**c.state_dict(), **cbest.state(i)})
        timing["controller"] = time.perf_counter() - t

        t = time.perf_counter()
        ros = []
        for i in range(n):
            _, _, _, ref, q0 = setups[i]
            em, ro = evaluate_controller(ctrls[i], preds[i], robot, ref, q0, cres[i])
            per_seed[i].update(em)
            ros.append(ro)
            mdir = out / "members" / str(i)
            save_outputs(mdir, preds[i], ctrls[i], robot, ref, ro)
            write_json(mdir / "metrics.json", per_seed[i])
        timing["evaluation"] = time.perf_counter() - t
        for name in ("predictor.pt", "controller.pt", "rollout.npz"):
            shutil.copyfile(out / "members" / "0" / name, out / name)
        # as the sequential path stores them: each member's checkpoint dict
        models = {"seeds": seeds, "predictor": [checkpoint_payload(p) for p in preds],
                  "controller": [checkpoint_payload(c) for c in ctrls]}
        buf = io.BytesIO()
        torch.save(models, buf)
        atomic_write_bytes(out / "population_models.pt", buf.getvalue())
        if cfg.get("figures", True):
            t = time.perf_counter()
            _figures(out, logger, robot, datas[0], preds[0], sp[0], par[0], cres[0], setups[0][3], ros[0])
            timing["figures"] = time.perf_counter() - t
        metrics.update({k: v for k, v in per_seed[0].items() if k != "seed"})
        metrics["status"] = "ok" if all(m.get("status") == "ok" for m in per_seed) else "diverged"
        metrics.update(summarise(per_seed))
        metrics["population.per_seed"] = per_seed
    except Exception as e:
        metrics.update(failure_metrics(e))
        raise
    finally:
        timing["total"] = timing["population_total"] = time.perf_counter() - t_start
        metrics.update({f"timing_s.{k}": v for k, v in timing.items()})
        if "tracking.mse" in metrics:
            if not math.isfinite(metrics["tracking.mse"]):
                metrics["status"] = "diverged"
            logger.hparams(flat_hparams(_hparam_view(cfg)),
                           {k.replace(".", "/", 1): v for k, v in metrics.items()
                            if k.startswith(("tracking.", "predictor.", "controller.", "population.tracking."))
                            and isinstance(v, (int, float))})
        logger.close()
        write_json(out / "metrics.json", metrics)
    return metrics


# --------------------------------------------------------------------------- sequential


def _run_sequential(parts, cfg: dict, out_dir, resume: bool, why: str) -> dict:
    """The members one after another through the single-run code."""
    from .pipeline import run_single

    out = Path(out_dir)
    n = int(cfg["population"])
    seeds = [int(cfg["seed"]) + i for i in range(n)]
    t0 = time.perf_counter()
    per_seed: list[dict] = []
    metrics: dict = {"seed": seeds[0], "status": "ok", "population.size": n, "population.seeds": seeds,
                     "population.mode": "sequential", "population.sequential_because": why}
    try:
        for i, s in enumerate(seeds):
            mcfg = dict(cfg, seed=s, population=1)
            if i > 0:
                mcfg["figures"] = False  # figures of member 0 only (3 s each)
            mdir = out / "members" / str(i)
            m = run_single(parts, mcfg, mdir, resume=resume and (mdir / "checkpoints").is_dir())
            per_seed.append(m)
    except Exception as e:
        metrics.update({"status": "diverged" if isinstance(e, Diverged) else "error",
                        "population.failed_member": len(per_seed), "error": f"{type(e).__name__}: {e}"})
        metrics["population.per_seed"] = per_seed
        write_json(out / "metrics.json", metrics)
        raise
    m0 = out / "members" / "0"
    for name in ("predictor.pt", "controller.pt", "rollout.npz"):
        shutil.copyfile(m0 / name, out / name)
    if (m0 / "figures").is_dir():
        shutil.copytree(m0 / "figures", out / "figures", dirs_exist_ok=True)
    models = {"seeds": seeds, "predictor": [], "controller": []}
    for i in range(n):
        for kind in ("predictor", "controller"):
            models[kind].append(load_checkpoint(out / "members" / str(i) / f"{kind}.pt"))
    buf = io.BytesIO()
    torch.save(models, buf)
    atomic_write_bytes(out / "population_models.pt", buf.getvalue())

    metrics.update({k: v for k, v in per_seed[0].items() if k not in ("seed",)})
    metrics["status"] = "ok" if all(m.get("status") == "ok" for m in per_seed) else "diverged"
    metrics.update(summarise(per_seed))
    metrics["population.per_seed"] = per_seed
    metrics["timing_s.population_total"] = time.perf_counter() - t0
    metrics["timing_s.total"] = metrics["timing_s.population_total"]
    if not math.isfinite(metrics.get("tracking.mse", float("nan"))):
        metrics["status"] = "diverged"
    write_json(out / "metrics.json", metrics)
    return metrics
