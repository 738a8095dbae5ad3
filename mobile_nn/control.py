"""Closed-loop control and online training of the controller through a frozen model.

At step k the controller maps its inputs z(k) to wheel speeds u(k); the frozen predictor
gives q_m(k+1) = P(u(k), q(k)); the error q_r(k+1) - q_m(k+1) in the robot frame (eq. 37)
is the loss of eq. 32, and autograd through the predictor supplies the Jacobian
d q_m / d u of eq. 38-41. The control is then applied to the real robot.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import torch
from tqdm.auto import tqdm

from .errors import Diverged
from .identification import StageResult, pose_sq_error
from .models.base import Controller, Predictor, script
from .models.mlp import error_features
from .optim import StageConfig, check_finite, lr_at, make_optimizer
from .robot import Unicycle, robot_frame_error
from .sgd import SGD
from .trajectories import Reference

__all__ = ["Rollout", "closed_loop", "train_controller", "model_loss", "FRAMES", "JACOBIANS"]

FRAMES = ("exact", "literal")
WRITTEN_CHUNKS = True  # False: every chunk through autograd (tests compare the two)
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


def _fusable(controller) -> bool:
    from .models.mlp import MLPController

    return (type(controller) is MLPController and controller.inputs_kind == "error"
            and controller.act_name == "bipolar")


@script
def _mlp_unicycle_loop(q0: torch.Tensor, qr1: torch.Tensor, dr: torch.Tensor, V: torch.Tensor,
                       Vb: torch.Tensor, W: torch.Tensor, Wb: torch.Tensor, u_c: torch.Tensor,
                       u_s: torch.Tensor, d_scale2: torch.Tensor, Ts: float, L: float):
    """The closed loop of MLPController (error inputs, bipolar) on the Unicycle, the same
    aten ops in the same order as the eager modules (so the same numbers, bit for bit),
    without the Python interpreter between them. V and W are (B, ., .): B = 1 for one
    controller, B = P for P stacked ones (q0 then (P, R, 3)); see ``models.base.mm1``."""
    q = q0
    u_prev = torch.zeros(q0.shape[:-1] + [2], dtype=q0.dtype)
    qs = [q]
    us: list[torch.Tensor] = []
    ups: list[torch.Tensor] = []
    Vt, Wt = V.mT, W.mT
    B = V.shape[0]
    for k in range(qr1.shape[-2]):
        z = error_features(q, qr1[..., k, :], dr[..., k, :], (u_prev - u_c) / u_s, d_scale2)  # .features
        # MLPController.forward (bipolar = tanh(0.5 x))
        zv = (z.reshape(B, -1, z.shape[-1]) @ Vt).reshape(z.shape[:-1] + [Vt.shape[-1]])
        hc = torch.tanh(0.5 * (zv - Vb))
        hw = (hc.reshape(B, -1, hc.shape[-1]) @ Wt).reshape(hc.shape[:-1] + [Wt.shape[-1]])
        u = u_c + u_s * (hw - Wb)
        # Unicycle.step
        vr, vl = u[..., 0], u[..., 1]
        v, w = (vr + vl) / 2.0, (vr - vl) / L
        th0 = q[..., 2]
        q = q + Ts * torch.stack((v * torch.cos(th0), v * torch.sin(th0), w), dim=-1)
        ups.append(u_prev)
        qs.append(q)
        us.append(u)
        u_prev = u
    return torch.stack(qs, -2), torch.stack(us, -2), torch.stack(ups, -2)


def _written_chunk(controller, predictor, frame: str, jacobian: str, horizon: int) -> bool:
    """Whether a training chunk's loss and gradient can come from :func:`_chunk_loss_grad`
    (the default pair, the paper's greedy loss) instead of autograd."""
    from .models.elman import ModifiedElman

    return (horizon == 1 and frame == "exact" and jacobian == "predictor" and _fusable(controller)
            and type(predictor) is ModifiedElman and predictor._scripted_free_run()
            and all(p.requires_grad for p in controller.parameters())
            and controller.V.dtype == predictor.VH.dtype)


@script
def _chunk_loss_grad(q_m: torch.Tensor, up: torch.Tensor, hco_prev: torch.Tensor, h_prev: torch.Tensor,
                     r1: torch.Tensor, r2: torch.Tensor, V: torch.Tensor, Vb: torch.Tensor, W: torch.Tensor,
                     Wb: torch.Tensor, u_c: torch.Tensor, u_s: torch.Tensor, d_scale2: torch.Tensor,
                     alpha: torch.Tensor, beta: torch.Tensor, pu_c: torch.Tensor, pu_s: torch.Tensor,
                     q_c: torch.Tensor, q_s: torch.Tensor, VH: torch.Tensor, VC: torch.Tensor, pVb: torch.Tensor,
                     pW: torch.Tensor, pWb: torch.Tensor, d_scale: torch.Tensor):
    """One training chunk of the batched controller stage for the default pair (error-input
    bipolar MLPController, bipolar pose/increment ModifiedElman, exact frame, H = 1): the
    eager forward's ops (``features``, ``forward``, ``step``, :func:`model_loss`, mean), then
    the backward autograd runs, written out: its formulas (``tanh_backward``, the bmm and
    broadcast-sum rules, ``pow``'s ``grad * (2 * e)``), in its accumulation order (the
    heading's three gradient terms arrive sin, wrap, cos), so the gradients are autograd's
    bit for bit (tests/test_training.py), from ~50 ops instead of ~150 graph nodes.
    Returns (loss, the one-step predictions q_m(k+1), dV, dVb, dW, dWb)."""
    two_pi = 2.0 * math.pi
    # ---- forward: MLPController.features (error inputs)
    z = error_features(q_m, r1, r2 - r1, (up - u_c) / u_s, d_scale2)
    # MLPController.forward (mm1: batch-of-one bmm)
    nz, nh = z.shape[-1], V.shape[0]
    a1 = (z.reshape(1, -1, nz) @ V.mT.unsqueeze(0)).reshape(z.shape[:-1] + [nh])
    hc = torch.tanh(0.5 * (a1 - Vb))
    X = (hc.reshape(1, -1, nh) @ W.mT.unsqueeze(0)).reshape(hc.shape[:-1] + [2]) - Wb
    u = u_c + u_s * X
    # ModifiedElman.step
    hco = alpha * hco_prev + beta * h_prev
    G = torch.cat(((u - pu_c) / pu_s, (q_m - q_c) / q_s), dim=-1)
    H = VH.shape[0]
    net = (G.reshape(1, -1, G.shape[-1]) @ VH.mT.unsqueeze(0)).reshape(G.shape[:-1] + [H]) \
        + (hco.reshape(1, -1, H) @ VC.mT.unsqueeze(0)).reshape(hco.shape[:-1] + [H]) - pVb
    h = torch.tanh(0.5 * net)
    O = (h.reshape(1, -1, H) @ pW.mT.unsqueeze(0)).reshape(h.shape[:-1] + [3]) - pWb
    q2 = q_m + d_scale * O
    # model_loss(frame="exact"): robot_frame_error, 0.5 |e|^2, mean
    dx = r1[..., 0] - q2[..., 0]
    dy = r1[..., 1] - q2[..., 1]
    th2 = q2[..., 2]
    c2, s2 = torch.cos(th2), torch.sin(th2)
    ns2 = -s2
    a = r1[..., 2] - th2
    e2 = torch.stack((c2 * dx + s2 * dy, ns2 * dx + c2 * dy, a - two_pi * torch.round(a / two_pi)), dim=-1)
    lk = 0.5 * (e2 ** 2).sum(-1)
    loss = 0.0 + lk.mean()
    # ---- backward, as autograd runs it
    g = torch.ones([], dtype=q2.dtype).expand(lk.shape) / lk.numel()
    g = (g * 0.5).unsqueeze(-1).expand(e2.shape)
    g = g * (2.0 * e2.pow(1.0))
    gA, gB, gD = g.unbind(-1)
    g_dx = gA * c2 + gB * ns2
    g_dy = gA * s2 + gB * c2
    g_c2 = gA * dx + gB * dy
    g_s2 = gA * dy + (-(gB * dx))
    g_th = (g_s2 * th2.cos() + (-gD)) + g_c2 * -th2.sin()
    g_O = torch.stack((-g_dx, -g_dy, g_th), dim=-1) * d_scale
    g_h = g_O.reshape(1, -1, 3).bmm(pW.mT.unsqueeze(0).transpose(1, 2)).reshape(h.shape)
    g_net = torch.ops.aten.tanh_backward(g_h, h) * 0.5
    g_G = g_net.reshape(1, -1, H).bmm(VH.mT.unsqueeze(0).transpose(1, 2)).reshape(G.shape)
    g_X = (g_G[..., 0:2] / pu_s) * u_s
    lead = list(range(g_X.dim() - 1))  # autograd's sum_to over the broadcast (leading) dims
    g_Wb = torch.neg(g_X).sum(lead, keepdim=True).view(Wb.shape)
    g_W = hc.reshape(1, -1, nh).transpose(1, 2).bmm(g_X.reshape(1, -1, 2)).squeeze(0).transpose(-2, -1)
    g_hc = g_X.reshape(1, -1, 2).bmm(W.mT.unsqueeze(0).transpose(1, 2)).reshape(hc.shape)
    g_a = torch.ops.aten.tanh_backward(g_hc, hc) * 0.5
    g_Vb = torch.neg(g_a).sum(lead, keepdim=True).view(Vb.shape)
    g_V = z.reshape(1, -1, nz).transpose(1, 2).bmm(g_a.reshape(1, -1, nh)).squeeze(0).transpose(-2, -1)
    return loss, q2, g_V.contiguous(), g_Vb, g_W.contiguous(), g_Wb


@torch.no_grad()
def closed_loop(controller: Controller, plant: Unicycle, ref: Reference, q0: torch.Tensor,
                n_steps: int | None = None) -> Rollout:
    """Drive ``plant`` from ``q0`` (..., 3) along ``ref`` with fixed controller weights."""
    n = ref.n_steps if n_steps is None else n_steps
    qr1, qr2 = _refs(ref, n)
    if _fusable(controller) and type(plant) is Unicycle and q0.dtype == controller.V.dtype:
        c = controller
        q, u, up = _mlp_unicycle_loop(q0, qr1, qr2 - qr1, c.V[None], c.Vb, c.W[None], c.Wb, c.u_centre, c.u_scale,
                                      c.d_scale2, float(plant.Ts), float(plant.L))
        return Rollout(q, u, up)
    return _closed_loop_eager(controller, plant, qr1, qr2, q0, n)


def _closed_loop_eager(controller, plant, qr1, qr2, q0, n) -> Rollout:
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
    ``cfg.stop_at_mse`` ends the stage after the first epoch whose monitored MSE is at or
    below it. The monitored MSE of an epoch is the closed-loop tracking MSE of the first robot on the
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
    written = WRITTEN_CHUNKS and cfg.mode == "batched" and _written_chunk(controller, predictor, frame, jacobian,
                                                                          horizon)

    res.target_reached_unix = None

    def stop(mse: float) -> bool:
        hit = cfg.stop_at_mse is not None and mse <= cfg.stop_at_mse
        if hit and res.target_reached_unix is None:
            res.target_reached_unix = time.time()  # wall clock, for benchmarks/time_to_target.py
        return hit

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
            if stop(mse):  # the weights that scored it, before this epoch's updates
                res.model_history.append(float("nan"))
                break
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
                opt.zero_grad(set_to_none=True)
                if written:  # autograd's gradient, written out and scripted
                    c, p = controller, predictor
                    with torch.no_grad():
                        loss, q_first, *grads = _chunk_loss_grad(
                            q_m, up, st[0], st[1], qe[..., idx + 1, :], qe[..., idx + 2, :], c.V, c.Vb, c.W,
                            c.Wb, c.u_centre, c.u_scale, c.d_scale2, p.alpha, p.beta, p.u_centre, p.u_scale,
                            p.q_centre, p.q_scale, p.VH, p.VC, p.Vb, p.W, p.Wb, p.d_scale)
                    for w, gr in zip(params, grads):
                        w.grad = gr
                else:
                    loss = 0.0
                    for j in range(horizon):
                        r1, r2 = qe[..., idx + 1 + j, :], qe[..., idx + 2 + j, :]
                        u = controller(controller.features(q_m, r1, r2, up))
                        q_m, st = _predict(predictor, plant, jacobian, u, q_m, st)
                        loss = loss + model_loss(r1, q_m, frame).mean()
                        if j == 0:
                            q_first = q_m
                        up = u
                    loss.backward()
                check_finite(loss, params, stage, ep)
                opt.step()
                model_sq += float(pose_sq_error(qr1[..., idx, :], q_first.detach()).sum())
            model_mse = model_sq / (n * max(1, ro.q[..., 0, 0].numel()))
        else:
            mse, model_mse = _online_epoch(controller, predictor, plant, jacobian, qr1, qr2, q0, n,
                                           opt, frame, params, stage, ep)
            res.record(mse, ep, controller, cfg.keep_best, stage)
            stop(mse)  # timestamp the first epoch at the target before logging and checkpoints
        res.model_history.append(model_mse)
        if log is not None:
            log("controller/tracking_mse", mse, ep)
            log("controller/model_mse", model_mse, ep)
        bar.set_postfix(mse=f"{mse:.2e}", refresh=False)
        if checkpoint is not None:
            checkpoint.after_epoch(ep, controller, opt, res)
        if stop(mse):
            break
    bar.close()
    if cfg.keep_best and res.best_state is not None:
        controller.load_state_dict(res.best_state)
    res.best_state = None
    return res


def _online_epoch(controller, predictor, plant, jacobian, qr1, qr2, q0, n, opt, frame, params,
                  stage, ep):
    """The paper's rule: a gradient step after every control step, then the plant moves."""
    fast = _fast_online_epoch(controller, predictor, plant, jacobian, qr1, qr2, q0, n, opt, frame)
    if fast is not None:
        mse, model_mse, finite = fast
        if not finite or not math.isfinite(mse):
            raise Diverged(stage, ep, "non-finite weights or tracking error (per-step SGD)")
        return mse, model_mse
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
        check_finite(loss, params, stage, ep)
        opt.step()
        u = u.detach()
        with torch.no_grad():
            q = plant.step(q, u)
            sq += float(pose_sq_error(qr1[..., k, :], q).reshape(-1)[0])
            msq += float(pose_sq_error(qr1[..., k, :], q_m.detach()).reshape(-1)[0])
        u_prev = u
    return sq / n, msq / n




@script
def _fast_loop(q0: torch.Tensor, rq: torch.Tensor, Ak: torch.Tensor, B4: torch.Tensor, PG: torch.Tensor,
               QW: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor):
    """Feature-major (rows = quantities, columns = robots) closed loop on preallocated
    buffers, every step ~20 in-place/out= ops; see :func:`fast_closed_loop` for the
    weights. q0 (3, R), rq (N, 3, 1); returns poses (N+1, 3, R), controls (N, 2, R),
    predictions (N, 3, R)."""
    n = rq.shape[0]
    R = q0.shape[1]
    H = alpha.shape[0]
    NH = Ak.shape[1]
    dt_ = q0.dtype
    # Z: the controller's inputs [c*dx, c*dy, s*dx, s*dy, dth, c, s, 1, ur, ul] + [Ts*v, Ts*w]
    Z = torch.zeros((12, R), dtype=dt_)
    Z[7].fill_(1.0)
    # G: [hc (NH), 1, x, y, th, context (H), h (H)], so each layer is one mm on a row block
    G = torch.zeros((NH + 4 + 2 * H, R), dtype=dt_)
    G[NH].fill_(1.0)
    G[NH + 1:NH + 4].copy_(q0)
    D = torch.empty((2, R), dtype=dt_)
    r = torch.empty((1, R), dtype=dt_)
    qs = torch.empty((n + 1, 3, R), dtype=dt_)
    us = torch.empty((n, 2, R), dtype=dt_)
    qm = torch.empty((n, 3, R), dtype=dt_)
    qs[0].copy_(q0)
    prod, dth, cs, cos_, sin_ = Z[0:4].view(2, 2, R), Z[4:5], Z[5:7], Z[5:6], Z[6:7]
    zc, uv, u, tv, tw = Z[0:10], Z[8:12], Z[8:10], Z[10:11], Z[11:12]
    hc, gc, q = G[0:NH], G[0:NH + 1], G[NH + 1:NH + 4]
    xy, th = G[NH + 1:NH + 3], G[NH + 3:NH + 4]
    hco, h = G[NH + 4:NH + 4 + H], G[NH + 4 + H:NH + 4 + 2 * H]
    gp, gq = G[0:NH + 4 + H], G[NH:NH + 4 + 2 * H]
    two_pi = 2.0 * 3.141592653589793
    inv_two_pi = 1.0 / two_pi
    for k in range(n):
        rk = rq[k]
        torch.sub(rk[0:2], xy, out=D)
        torch.sub(rk[2:3], th, out=dth)
        torch.mul(dth, inv_two_pi, out=r)
        dth.add_(r.round_(), alpha=-two_pi)
        torch.cos(th, out=cos_)
        torch.sin(th, out=sin_)
        # [c; s] x [dx, dy]: the body-frame error is linear in these four products
        torch.mul(cs.unsqueeze(1), D.unsqueeze(0), out=prod)
        torch.mm(Ak[k], zc, out=hc)
        hc.tanh_()
        torch.mm(B4, gc, out=uv)
        us[k].copy_(u)
        # predictor (series-parallel: the measured pose is its input), then the plant
        hco.mul_(alpha).addcmul_(h, beta)
        torch.mm(PG, gp, out=h)
        h.tanh_()
        torch.mm(QW, gq, out=qm[k])
        xy.addcmul_(cs, tv)
        th.add_(tw)
        qs[k + 1].copy_(q)
    return qs, us, qm


@torch.inference_mode()
def fast_closed_loop(controller: Controller, predictor: Predictor | None, plant: Unicycle, ref: Reference,
                     q0: torch.Tensor, n_steps: int | None = None, dtype: torch.dtype = torch.float32):
    """A no-gradient closed loop for many robots at once (evaluation, Monte-Carlo), the
    frozen predictor running beside each robot: returns poses (R, N+1, 3), controls
    (R, N, 2) and the predictor's one-step predictions (R, N, 3).

    Same maths as :func:`closed_loop` (+ ``predictor.step``), rearranged for speed:
    feature-major tensors (rows = quantities, columns = robots) in preallocated buffers,
    the input/output scalings and the bipolar 1/2 folded into the weights, the reference
    terms folded into a per-step controller matrix (the body-frame errors are linear in
    c*dx, c*dy, s*dx, s*dy and the reference increment's in c, s), the controller's output
    layer folded into the predictor's input layer and the unicycle's (v, w), the heading
    wrap as a rounding, cos/sin shared by the controller and the plant, scripted and by
    default in float32; so it agrees with :func:`closed_loop` to float32 rounding, not bit
    for bit (float64: ~1e-14). Needs an MLPController (error inputs, bipolar) and a
    ModifiedElman (bipolar, pose features, increment target) or no predictor; q0 is (R, 3).
    """
    from .models.elman import ModifiedElman

    if not _fusable(controller):
        raise ValueError("fast_closed_loop needs MLPController(inputs='error', activation='bipolar')")
    n = ref.n_steps if n_steps is None else n_steps
    qr1, qr2 = _refs(ref, n)
    if qr1.dim() != 2:
        raise ValueError("fast_closed_loop needs one reference shared by all robots")
    f64 = torch.float64
    c = controller
    # on z = [ex, ey, eth, fx, fy, ur, ul] (the reference heading increment is a per-step bias)
    V = c.V.to(f64)
    ds = c.d_scale2.to(f64)
    us_, uc = c.u_scale.to(f64).expand(2), c.u_centre.to(f64).expand(2)
    A = 0.5 * torch.cat((V[:, :5] / ds[:5], V[:, 6:] / us_), 1)
    dr = (qr2 - qr1).to(f64)
    a = 0.5 * (V[:, 5:6] * (dr[:, 2] / ds[5])[None, :] - c.Vb.to(f64)[:, None]
               - (V[:, 6:] @ (uc / us_))[:, None])
    # per step on [c*dx, c*dy, s*dx, s*dy, eth, c, s, 1, ur, ul]: ex = c dx + s dy,
    # ey = c dy - s dx, fx = c rx + s ry, fy = c ry - s rx
    r0, r1 = dr[:, 0:1], dr[:, 1:2]
    Ai = A.unbind(1)
    Ak = torch.stack([t.expand(n, -1) for t in (
        Ai[0], Ai[1], -Ai[1], Ai[0], Ai[2], Ai[3] * r0 + Ai[4] * r1, Ai[3] * r1 - Ai[4] * r0, a.mT, Ai[5], Ai[6])], -1)
    B = us_[:, None] * c.W.to(f64)
    b = uc - us_ * c.Wb.to(f64)
    Ts, L = float(plant.Ts), float(plant.L)
    # u = B hc + b, then (Ts v, Ts w) of the unicycle: [ur, ul, Ts v, Ts w] = B4 [hc; 1]
    M = torch.tensor([[1.0, 0.0], [0.0, 1.0], [Ts / 2, Ts / 2], [Ts / L, -Ts / L]], dtype=f64)
    B4 = torch.cat((M @ B, (M @ b)[:, None]), 1)
    if predictor is None:
        H = 1
        P, p, PC = torch.zeros(H, 5, dtype=f64), torch.zeros(H, dtype=f64), torch.zeros(H, H, dtype=f64)
        al, be = torch.zeros(H, 1, dtype=f64), torch.zeros(H, 1, dtype=f64)
        PW, pw = torch.zeros(3, H, dtype=f64), torch.zeros(3, dtype=f64)
    else:
        e = predictor
        if not (type(e) is ModifiedElman and e.act_name == "bipolar" and e.features_kind == "pose"
                and e.target == "increment"):
            raise ValueError("fast_closed_loop needs a ModifiedElman (bipolar, pose features, increment)")
        VH = e.VH.to(f64)
        scale_in = torch.cat((e.u_scale.to(f64).expand(2), e.q_scale.to(f64)))
        centre_in = torch.cat((e.u_centre.to(f64).expand(2), e.q_centre.to(f64)))
        P = 0.5 * VH / scale_in
        p = 0.5 * (-(VH @ (centre_in / scale_in)) - e.Vb.to(f64))
        PC = 0.5 * e.VC.to(f64)
        H = PC.shape[0]
        al, be = e.alpha.to(f64)[:, None], e.beta.to(f64)[:, None]
        d = e.d_scale.to(f64)
        PW, pw = d[:, None] * e.W.to(f64), -d * e.Wb.to(f64)
    # predictor pre-activation on [hc, 1, q, context]; q_m = q + PW h + pw on [1, q, context, h]
    PG = torch.cat((P[:, :2] @ B, (p + P[:, :2] @ b)[:, None], P[:, 2:5], PC), 1)
    QW = torch.cat((pw[:, None], torch.eye(3, dtype=f64), torch.zeros(3, H, dtype=f64), PW), 1)
    args = [t.to(dtype).contiguous() for t in (qr1.to(f64)[:, :, None], Ak, B4, PG, QW, al, be)]
    q0t = q0.reshape(-1, 3).to(dtype).mT.contiguous()
    qs, us, qm = _fast_loop(q0t, *args)
    return qs.permute(2, 0, 1), us.permute(2, 0, 1), qm.permute(2, 0, 1)


@script
def _online_epoch_sgd(q0: torch.Tensor, qr1: torch.Tensor, dr: torch.Tensor,
                      V: torch.Tensor, Vb: torch.Tensor, W: torch.Tensor, Wb: torch.Tensor,
                      u_c: torch.Tensor, u_s: torch.Tensor, d_scale2: torch.Tensor,
                      VH: torch.Tensor, VC: torch.Tensor, PVb: torch.Tensor, PW: torch.Tensor, PWb: torch.Tensor,
                      alpha: torch.Tensor, beta: torch.Tensor, q_c: torch.Tensor, q_s: torch.Tensor,
                      d_scale: torch.Tensor, lr: float, literal: bool, Ts: float, L: float):
    """:func:`_online_epoch` for MLPController (error inputs, bipolar) through a
    ModifiedElman (bipolar, pose features, increment target) with plain SGD, gradients
    written out (eq. 37-49): no autograd graph per control step. q0 is (B, 3); returns
    (summed tracking sq. error of robot 0, summed model sq. error of robot 0, finite)."""
    B = q0.shape[0]
    q = q0
    u_prev = torch.zeros((B, 2), dtype=q0.dtype)
    hco = torch.zeros((B, VC.shape[0]), dtype=q0.dtype)
    h = torch.zeros_like(hco)
    sq = torch.zeros((), dtype=q0.dtype)
    msq = torch.zeros((), dtype=q0.dtype)
    inv_B = 1.0 / B
    for k in range(qr1.shape[0]):
        r1 = qr1[k]
        # controller (MLPController.features + forward)
        un = (u_prev - u_c) / u_s
        th = q[:, 2:3]
        c, s = torch.cos(th), torch.sin(th)
        d1 = r1 - q
        d = torch.cat((d1, dr[k].expand_as(d1)), dim=-1)
        x, y, t = d[:, 0::3], d[:, 1::3], d[:, 2::3]
        t1 = t[:, :1]
        t = torch.cat((torch.atan2(torch.sin(t1), torch.cos(t1)), t[:, 1:]), dim=-1)
        e = torch.stack((c * x + s * y, c * y - s * x, t), dim=-1).flatten(-2)
        z = torch.cat((e / d_scale2, un), dim=-1)
        hc = torch.tanh(0.5 * (z @ V.t() - Vb))
        u = u_c + u_s * (hc @ W.t() - Wb)
        # predictor step from the measured pose
        hco = hco * alpha + h * beta
        G = torch.cat(((u - u_c) / u_s, (q - q_c) / q_s), dim=-1)
        h = torch.tanh(0.5 * (G @ VH.t() + hco @ VC.t() - PVb))
        q_m = q + d_scale * (h @ PW.t() - PWb)
        # d loss / d q_m (the loss is the mean over robots of eq. 32)
        dx, dy = r1[0] - q_m[:, 0], r1[1] - q_m[:, 1]
        dth = r1[2] - q_m[:, 2]
        dth = torch.atan2(torch.sin(dth), torch.cos(dth))
        if literal:
            cm, sm = torch.cos(q_m[:, 2]), torch.sin(q_m[:, 2])
            g_qm = -torch.stack((cm * dx + sm * dy, -sm * dx + cm * dy, dth), dim=-1) * inv_B
        else:
            g_qm = -torch.stack((dx, dy, dth), dim=-1) * inv_B
        # back through the frozen predictor to u
        dnet = ((g_qm * d_scale) @ PW) * (0.5 * (1.0 - h * h))
        g_u = (dnet @ VH[:, :2]) / u_s
        # and through the controller to its weights
        g_uff = g_u * u_s
        dnet_c = (g_uff @ W) * (0.5 * (1.0 - hc * hc))
        W.sub_(lr * (g_uff.t() @ hc))
        Wb.add_(g_uff.sum(0), alpha=lr)
        V.sub_(lr * (dnet_c.t() @ z))
        Vb.add_(dnet_c.sum(0), alpha=lr)
        # the plant moves with the applied control
        vr, vl = u[:, 0], u[:, 1]
        v, w = (vr + vl) / 2.0, (vr - vl) / L
        th0 = q[:, 2]
        q = q + Ts * torch.stack((v * torch.cos(th0), v * torch.sin(th0), w), dim=-1)
        eq = r1 - q[0]
        eq_th = torch.atan2(torch.sin(eq[2:]), torch.cos(eq[2:]))
        sq = sq + eq[0] * eq[0] + eq[1] * eq[1] + eq_th[0] * eq_th[0]
        msq = msq + dx[0] * dx[0] + dy[0] * dy[0] + dth[0] * dth[0]
        u_prev = u
    finite = bool(torch.isfinite(V).all()) and bool(torch.isfinite(W).all()) and bool(torch.isfinite(sq))
    return sq, msq, finite


def _fast_online_epoch(controller, predictor, plant, jacobian, qr1, qr2, q0, n, opt, frame):
    """The written-out-gradient version of :func:`_online_epoch` when it applies, else None."""
    from .models.elman import ModifiedElman

    e = predictor
    if not (_fusable(controller) and jacobian == "predictor" and type(e) is ModifiedElman
            and e.act_name == "bipolar" and e.features_kind == "pose" and e.target == "increment"
            and type(plant) is Unicycle and isinstance(opt, SGD) and qr1.dim() == 2
            and q0.dim() <= 2 and all(p.requires_grad for p in controller.parameters())):
        return None
    from .identification import _plain_sgd

    if not _plain_sgd(opt):
        return None
    c = controller
    from .ckernels import mlp_online_epoch

    qb = q0.reshape(-1, 3).contiguous()
    args = (qb, qr1[:n].contiguous(), (qr2 - qr1)[:n].contiguous(), c.V, c.Vb, c.W, c.Wb, c.u_centre, c.u_scale,
            c.d_scale2, e.VH, e.VC, e.Vb, e.W, e.Wb, e.alpha, e.beta, e.q_centre, e.q_scale, e.d_scale,
            float(opt.param_groups[0]["lr"]), frame == "literal", float(plant.Ts), float(plant.L))
    out = mlp_online_epoch(*args)  # compiled, when available
    if out is None:
        with torch.no_grad():
            out = _online_epoch_sgd(*args)
    sq, msq, finite = out
    return float(sq) / n, float(msq) / n, bool(finite)
