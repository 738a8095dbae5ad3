"""Closed-loop control and online training of the controller through a frozen model.

At step k the controller maps its inputs z(k) to wheel speeds u(k); the frozen predictor
gives q_m(k+1) = P(u(k), q(k)); the error q_r(k+1) - q_m(k+1) in the robot frame (eq. 37)
is the loss of eq. 32, and autograd through the predictor supplies the Jacobian
d q_m / d u of eq. 38-41. The control is then applied to the real robot.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from tqdm.auto import tqdm

from .errors import Diverged
from .identification import StageResult, pose_sq_error
from .models.base import Controller, Predictor
from .optim import StageConfig, lr_at, make_optimizer
from .robot import Unicycle, robot_frame_error
from .trajectories import Reference

__all__ = ["Rollout", "closed_loop", "train_controller", "model_loss", "FRAMES", "JACOBIANS"]

FRAMES = ("exact", "literal")
JACOBIANS = ("predictor", "plant")


@dataclass
class Rollout:
    """A closed-loop run: poses ``q`` (..., N+1, 3), applied ``u`` (..., N, 2) and the
    previous control each step saw, ``u_prev`` (..., N, 2)."""

    q: torch.Tensor
    u: torch.Tensor
    u_prev: torch.Tensor


def _refs(ref: Reference, n: int):
    """q_r(k+1) and q_r(k+2) for k = 0..n-1; a batched reference (..., N, 3) gives each
    robot its own reference."""
    qe = ref.q_ext
    return qe[..., 1:n + 1, :], qe[..., 2:n + 2, :]


@torch.no_grad()
def closed_loop(controller: Controller, plant: Unicycle, ref: Reference, q0: torch.Tensor,
                n_steps: int | None = None) -> Rollout:
    """Drive ``plant`` from ``q0`` (..., 3) along ``ref`` with fixed controller weights."""
    n = ref.n_steps if n_steps is None else n_steps
    qr1, qr2 = _refs(ref, n)
    q = q0
    u_prev = q0.new_zeros(q0.shape[:-1] + (2,))  # the robot is at rest before k = 0
    qs, us, ups = [q], [], []
    for k in range(n):
        u = controller(controller.features(q, qr1[..., k, :], qr2[..., k, :], u_prev))
        ups.append(u_prev)
        q = plant.step(q, u)
        qs.append(q)
        us.append(u)
        u_prev = u
    return Rollout(torch.stack(qs, -2), torch.stack(us, -2), torch.stack(ups, -2))


def model_loss(q_ref: torch.Tensor, q_m: torch.Tensor, frame: str = "exact") -> torch.Tensor:
    """Eq. 32 per step: 0.5 |e|^2 with e the robot-frame error of eq. 37.

    ``exact``: the true gradient of eq. 32 (the rotation is orthogonal, so the loss is the
    same in either frame). ``literal``: eq. 42/48 as printed, where the robot-frame ex, ey
    multiply the world-frame output weights; implemented as a surrogate whose gradient
    with respect to q_m is -e_robot.
    """
    e = robot_frame_error(q_ref, q_m)
    if frame == "exact":
        return 0.5 * (e ** 2).sum(-1)
    return -(e.detach() * q_m).sum(-1) + (0.5 * (e ** 2).sum(-1)).detach()


def _predict(predictor, plant, jacobian, u, q, state):
    if jacobian == "plant":
        return plant.step(q, u), state
    return predictor.step(u, q, state)


def train_controller(controller: Controller, predictor: Predictor | None, plant: Unicycle,
                     ref: Reference, q0: torch.Tensor, cfg: StageConfig, frame: str = "exact",
                     jacobian: str = "predictor",
                     log: Callable[[str, float, int], None] | None = None,
                     progress: bool = True, stage: str = "controller", checkpoint=None,
                     horizon: int = 1) -> StageResult:
    """Train ``controller`` online through the frozen ``predictor`` (or, as an ablation,
    through the differentiable plant itself with ``jacobian='plant'``).

    ``horizon`` H > 1 (batched mode) replaces the paper's greedy one-step loss by the loss
    summed over an H-step rollout of the frozen model from each visited pose, the
    controller closing the loop on the model's predictions, backpropagated through the
    whole rollout (the reference needs H + 1 samples of lookahead).

    ``q0`` may hold a batch of start poses (..., 3): every robot's steps enter the loss,
    which shows the controller errors around the reference and not only along one path.
    The monitored MSE of an epoch is the closed-loop tracking MSE of the first robot on the
    plant it actually drove during that epoch; ``keep_best`` keeps the best epoch's weights.
    Returns the history; ``res.model_mse`` holds eq. 32's MSE (reference vs prediction).
    """
    if frame not in FRAMES:
        raise ValueError(f"controller.frame must be one of {FRAMES}, got {frame!r}")
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian must be one of {JACOBIANS}, got {jacobian!r}")
    if jacobian == "predictor" and predictor is None:
        raise ValueError("controller training through the predictor needs a predictor")
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"controller.horizon must be an integer >= 1, got {horizon!r}")
    if horizon > 1 and cfg.mode != "batched":
        raise ValueError("controller.horizon > 1 needs controller.mode=batched")
    if ref.q_ext.shape[-2] < ref.n_steps + horizon + 1:
        raise ValueError(f"the reference has too little lookahead for controller.horizon={horizon}")
    frozen = [] if predictor is None else list(predictor.parameters())
    for p in frozen:
        p.requires_grad_(False)
    params = list(controller.parameters())
    opt = make_optimizer(params, cfg)
    res = StageResult()
    res.model_history = []
    n = ref.n_steps
    qr1, qr2 = _refs(ref, n)
    start = checkpoint.restore(controller, opt, res) if checkpoint is not None else 0
    bar = tqdm(range(start, cfg.epochs), desc=f"controller/{stage}", disable=not progress, leave=False,
               dynamic_ncols=True, initial=start, total=cfg.epochs)
    for ep in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, ep)
        if cfg.mode == "batched":
            ro = closed_loop(controller, plant, ref, q0, n)
            # monitored: the first robot of a batch (the nominal start pose)
            q_mon = ro.q if ro.q.dim() == 2 else ro.q.reshape(-1, n + 1, 3)[0]
            r_mon = qr1 if qr1.dim() == 2 else qr1.reshape(-1, n, 3)[0]
            mse = float(pose_sq_error(r_mon, q_mon[1:]).mean())
            res.record(mse, ep, controller, cfg.keep_best, stage)
            state = None
            if jacobian == "predictor":
                _, (_, *state) = predictor.record_states(ro.u, ro.q)
            chunks = torch.arange(n).tensor_split(cfg.updates_per_epoch)
            model_sq = 0.0
            qe = ref.q_ext
            for idx in chunks:
                q_m = ro.q[..., idx, :]
                up = ro.u_prev[..., idx, :]
                st = None if state is None else tuple(s[..., idx, :] for s in state)
                loss = 0.0
                for j in range(horizon):
                    r1, r2 = qe[..., idx + 1 + j, :], qe[..., idx + 2 + j, :]
                    u = controller(controller.features(q_m, r1, r2, up))
                    q_m, st = _predict(predictor, plant, jacobian, u, q_m, st)
                    loss = loss + model_loss(r1, q_m, frame).mean()
                    if j == 0:
                        q_first = q_m
                    up = u
                q_m = q_first
                opt.zero_grad(set_to_none=True)
                loss.backward()
                _check(loss, params, stage, ep)
                opt.step()
                model_sq += float(pose_sq_error(qr1[..., idx, :], q_m.detach()).sum())
            model_mse = model_sq / (n * max(1, ro.q[..., 0, 0].numel()))
        else:
            mse, model_mse = _online_epoch(controller, predictor, plant, jacobian, qr1, qr2, q0, n,
                                           opt, frame, params, stage, ep)
            res.record(mse, ep, controller, cfg.keep_best, stage)
        res.model_history.append(model_mse)
        if log is not None:
            log("controller/tracking_mse", mse, ep)
            log("controller/model_mse", model_mse, ep)
        bar.set_postfix(mse=f"{mse:.2e}", refresh=False)
        if checkpoint is not None:
            checkpoint.after_epoch(ep, controller, opt, res)
    bar.close()
    if cfg.keep_best and res.best_state is not None:
        controller.load_state_dict(res.best_state)
    res.best_state = None
    return res


def _online_epoch(controller, predictor, plant, jacobian, qr1, qr2, q0, n, opt, frame, params,
                  stage, ep):
    """The paper's rule: a gradient step after every control step, then the plant moves."""
    q = q0
    u_prev = q0.new_zeros(q0.shape[:-1] + (2,))
    state = None if predictor is None else predictor.initial_state(q0.shape[:-1])
    sq, msq = 0.0, 0.0
    for k in range(n):
        u = controller(controller.features(q, qr1[..., k, :], qr2[..., k, :], u_prev))
        if jacobian == "plant":
            q_m = plant.step(q, u)
        else:
            q_m, state = predictor.step(u, q, state)
            state = tuple(s.detach() for s in state)
        loss = model_loss(qr1[..., k, :], q_m, frame).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        _check(loss, params, stage, ep)
        opt.step()
        u = u.detach()
        with torch.no_grad():
            q = plant.step(q, u)
            sq += float(pose_sq_error(qr1[..., k, :], q).reshape(-1)[0])
            msq += float(pose_sq_error(qr1[..., k, :], q_m.detach()).reshape(-1)[0])
        u_prev = u
    return sq / n, msq / n


def _check(loss, params, stage, ep):
    if not torch.isfinite(loss):
        raise Diverged(stage, ep, f"non-finite loss {loss.item()}")
    for p in params:
        if p.grad is not None and not torch.isfinite(p.grad).all():
            raise Diverged(stage, ep, "non-finite gradient")
