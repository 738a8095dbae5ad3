"""The closed loop, and online training of the controller through a frozen model.

At step k the controller maps its inputs z(k) to wheel speeds u(k); the frozen predictor gives q_m(k+1) = P(u(k), q(k));
the error q_r(k+1) - q_m(k+1) in the robot frame (eq. 37) is the loss of eq. 32, and autograd through the predictor
supplies the Jacobian d q_m / d u of eq. 38-41. The control is then applied to the real robot.

:func:`closed_loop` is the one closed loop: training rollouts (:func:`rollout`),
evaluation, populations and the benchmarks all run it, and :class:`NeuralPolicy` is the one
way the neural controller is driven in it (the step API included)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import torch
from tqdm.auto import tqdm

from .identification import StageResult, pose_sq_error
from .layout import feature_major, stack_steps, zeros
from .members import Members, call
from .models.base import Controller, Predictor
from .optim import StageConfig, check_finite, is_residual_optimizer, lr_at, make_optimizer
from .robot import Unicycle, body_to_wheels, chord_speeds, robot_frame_error

__all__ = ["Rollout", "rollout", "Loop", "closed_loop", "NeuralPolicy", "train_controller", "model_loss", "FRAMES",
           "JACOBIANS", "SELECT"]

FRAMES, JACOBIANS, SELECT = ("exact", "literal"), ("predictor", "plant"), ("mse", "objective")


@dataclass
class Rollout:
    """A closed-loop run: poses ``q`` (..., N+1, 3), applied ``u`` (..., N, 2), the previous control each step saw,
    ``u_prev`` (..., N, 2), and, when a predictor ran beside the robot, its one-step predictions ``q_m`` (..., N, 3) and
    its recurrent state before each step, ``states`` (each (..., N, ...))."""

    q: torch.Tensor
    u: torch.Tensor
    u_prev: torch.Tensor
    q_m: torch.Tensor | None = None
    states: tuple[torch.Tensor, ...] = ()


class NeuralPolicy:
    """The paper's controller as a closed-loop policy (eq. 27-31): at step k its inputs come from the measured pose
    q(k), the references q_r(k+1), q_r(k+2) and its own previous command; with a ``predictor``, the frozen model runs
    beside the robot from the measured poses (series-parallel), as in training. Rollouts, evaluation and the step API
    all drive the controller through this one class.

    Args:
        controller: the controller (any :class:`~mobile_nn.models.base.Controller`).
        q_ref: reference poses q_r(0), q_r(1), ... (..., >= N + 2, 3).
        q0: the start pose(s) (..., 3): the robot is at rest before k = 0.
        predictor: run beside the robot (its predictions and states are kept per step when ``record``).
        record: keep every step's previous command, predictions and states."""

    def __init__(self, controller: Controller, q_ref: torch.Tensor, q0: torch.Tensor,
                 predictor: Predictor | None = None, record: bool = False):
        self.controller, self.q_ref, self.predictor, self.record = controller, q_ref, predictor, record
        self.u_prev = zeros(q0, q0.shape[:-1], 2)
        self.state = () if predictor is None else predictor.initial_state(q0.shape[:-1])
        self.last: tuple = ()  # (q(k), u(k-1), predictor state) of the latest step
        self.u_prevs, self.q_ms, self.states = [], [], []

    def command(self, k: int, q: torch.Tensor, u_prev: torch.Tensor) -> torch.Tensor:
        """u(k) from the measured pose and the previous command (no state changes)."""
        c = self.controller
        return c(c.features(q, self.q_ref[..., k + 1, :], self.q_ref[..., k + 2, :], u_prev))

    def __call__(self, k: int, q: torch.Tensor) -> torch.Tensor:
        u = self.command(k, q, self.u_prev)
        self.last = (q, self.u_prev, self.state)
        if self.record:
            self.u_prevs.append(self.u_prev)
            self.states.append(self.state)
        if self.predictor is not None:
            q_m, self.state = self.predictor.step(u, q, self.state)
            if self.record:
                self.q_ms.append(q_m)
        self.u_prev = u
        return u


@dataclass
class Loop:
    """What :func:`closed_loop` recorded: true poses ``q`` (..., N+1, 3), the measured ones,
    the wheel speeds the plant integrated ``u`` and the commands ``u_cmd`` (..., N, 2)."""

    q: torch.Tensor
    q_measured: torch.Tensor
    u: torch.Tensor
    u_cmd: torch.Tensor


def closed_loop(policy: Callable[[int, torch.Tensor], torch.Tensor], plant, q0: torch.Tensor, n_steps: int,
                apply: Callable | None = None, measure: Callable | None = None, observe: Callable | None = None,
                progress: str | None = None) -> Loop:
    """The one closed loop: at each step k the policy commands from the measured pose, the actuation turns the command
    into the wheel speeds the plant integrates, the plant moves, and the policy may learn from what it then measures.

    Args:
        policy: ``policy(k, q_measured) -> command`` (..., 2).
        plant: has ``step(q, u)``.
        q0: true start pose(s) (..., 3); a batch of robots is a leading shape.
        apply: ``apply(k, command) -> u`` (saturation, disturbances, dynamics); None: u = command.
        measure: ``measure(q) -> q_measured`` (sensor noise); None: exact poses.
        observe: ``observe(k, q_measured, command, q_measured_next)`` after each step.
        progress: a tqdm description, or None for no bar.
    Autograd records the loop or not, as the caller's context says."""
    q = feature_major(q0)  # as the models keep their features (mobile_nn.layout)
    q_meas = q if measure is None else measure(q)
    qs, qms, us, ucs = [q], [q_meas], [], []
    for k in tqdm(range(n_steps), desc=progress, disable=progress is None, leave=False):
        u_cmd = policy(k, q_meas)
        u = u_cmd if apply is None else apply(k, u_cmd)
        q = plant.step(q, u)
        q_next = q if measure is None else measure(q)
        if observe is not None:
            observe(k, q_meas, u_cmd, q_next)
        q_meas = q_next
        for steps, x in ((qs, q), (qms, q_meas), (us, u), (ucs, u_cmd)):
            steps.append(x)
    q_all, u_all = stack_steps(qs), stack_steps(us)
    return Loop(q_all, q_all if measure is None else stack_steps(qms), u_all,
                u_all if apply is None else stack_steps(ucs))


def rollout(controller: Controller, plant, q_ref: torch.Tensor, q0: torch.Tensor, n_steps: int,
            predictor: Predictor | None = None) -> Rollout:
    """:func:`closed_loop` of the :class:`NeuralPolicy` on ``plant`` from ``q0`` (..., 3)
    for ``n_steps`` along ``q_ref`` (..., >= n_steps + 2, 3) (a batched reference gives
    each robot its own), with ``predictor`` beside the robot if given."""
    pol = NeuralPolicy(controller, q_ref, q0, predictor, record=True)
    loop = closed_loop(pol, plant, q0, n_steps)
    return Rollout(loop.q, loop.u, stack_steps(pol.u_prevs), stack_steps(pol.q_ms) if pol.q_ms else None,
                   tuple(stack_steps(list(s)) for s in zip(*pol.states)))


def model_loss(q_ref: torch.Tensor, q_m: torch.Tensor, frame: str = "exact") -> torch.Tensor:
    """Eq. 32 per step: 0.5 |e|^2 with e the robot-frame error of eq. 37.

    ``exact``: the true gradient of eq. 32 (the rotation is orthogonal, so the loss is the same in either frame).
    ``literal``: eq. 42/48 as printed, where the robot-frame ex, ey multiply the world-frame output weights; implemented
    as a surrogate whose gradient with respect to q_m is -e_robot."""
    e = robot_frame_error(q_ref, q_m)
    if frame == "exact":
        return 0.5 * (e ** 2).sum(-1)
    return -(e.detach() * q_m).sum(-1) + (0.5 * (e ** 2).sum(-1)).detach()


def _predict(predictor, plant, u, q, state):
    """The model's q_m(k+1) and next state: the frozen predictor's, or (``predictor`` None,
    the ``jacobian=plant`` ablation) the differentiable plant's."""
    return (plant.step(q, u), state) if predictor is None else predictor.step(u, q, state)


def _first_robot(x: torch.Tensor, core: int) -> torch.Tensor:
    """The first robot of a batch of robots (x has ``core`` trailing dims per robot)."""
    return x if x.dim() == core else x.reshape((-1,) + tuple(x.shape[x.dim() - core:]))[0]


def train_controller(controller: Members, predictor: Members | None, plant: Unicycle, q_ref: torch.Tensor,
                     q0: torch.Tensor, n_steps: int, cfg: StageConfig, frame: str = "exact",
                     jacobian: str = "predictor", log: Callable[[str, list[float], int], None] | None = None,
                     progress: bool = True, stage: str = "controller", checkpoint=None,
                     horizon: int = 1, smoothness_weight: float = 0.0, q0_weight: float = 1.0,
                     select: str = "mse") -> StageResult:
    """Train the controller(s) online through the frozen predictor(s) (or, as an ablation,
    through the differentiable plant itself with ``jacobian='plant'``).

    Each epoch drives the robots along the reference with the current weights, records the predictor's context states
    along that path, then updates the controller on ``cfg.updates_per_epoch`` consecutive chunks of the steps.
    ``horizon`` H > 1 replaces the paper's greedy one-step loss by the loss summed over an H-step rollout of the frozen
    model from each visited pose, the controller closing the loop on the model's predictions, backpropagated through the
    whole rollout (``q_ref`` needs ``n_steps + H + 1`` samples).

    ``smoothness_weight`` w adds 0.5 w |du - du_ref|^2 per step (m/s) to the loss: the change of command du =
    u(k) - u(k-1) beyond du_ref, the reference chords' own, which a perfect tracker does not pay (the change from the
    rest input at a start is not counted). With a least-squares optimiser (:class:`~mobile_nn.lm.LevenbergMarquardt`)
    each update is a damped Gauss-Newton step on the same loss written as residuals, each robot's visited pose one
    sample; its damping floor is a trust region, since the poses were visited with the old weights.

    ``q0`` may hold a batch of start poses (..., 3): every robot's steps enter the loss, the first's (from q(0)) with
    weight ``q0_weight``. The monitored MSE of an epoch is the closed-loop tracking MSE of the first robot;
    ``keep_best`` keeps each member's best epoch by it (``select='objective'``: by it + w mean_k |du - du_ref|^2, in
    ``best_mse``), and a member whose monitored MSE reaches ``cfg.stop_at_mse`` trains no further (as its single run
    stops there); the stage ends when every member has. ``res.model_history`` holds eq. 32's MSE.

    Args:
        controller: the controller, or a population of them (trained in place).
        predictor: the frozen predictor(s), paired with the controllers; None with ``jacobian='plant'``.
        q_ref, q0: reference poses and start poses (a population's with the member dimension in front)."""
    for key, v, options in (("controller.frame", frame, FRAMES), ("jacobian", jacobian, JACOBIANS),
                            ("controller.select", select, SELECT)):
        if v not in options:
            raise ValueError(f"{key} must be one of {options}, got {v!r}")
    if jacobian == "predictor" and predictor is None:
        raise ValueError("controller training through the predictor needs a predictor")
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"controller.horizon must be an integer >= 1, got {horizon!r}")
    if horizon > 1 and cfg.mode != "batched":
        raise ValueError("controller.horizon > 1 needs controller.mode=batched")
    if not (math.isfinite(smoothness_weight) and smoothness_weight >= 0):
        raise ValueError(f"controller.smoothness_weight must be a finite number >= 0, got {smoothness_weight!r}")
    if not (math.isfinite(q0_weight) and q0_weight > 0) or (q0_weight != 1.0 and cfg.mode != "batched"):
        raise ValueError(f"controller.q0_weight must be a finite number > 0 (not 1: mode=batched), got {q0_weight!r}")
    if q_ref.shape[-2] < n_steps + horizon + 1:
        raise ValueError(f"the reference has too little lookahead for controller.horizon={horizon}")
    model = predictor if jacobian == "predictor" else None
    if predictor is not None:
        predictor.freeze()
    members = [controller] if model is None else [controller, model]

    def run(fn, *args):
        """fn(controller, predictor or None, *args) for every member."""
        return call(lambda c, *rest: fn(c, rest[0] if model is not None else None, *rest[len(members) - 1:]),
                    members, *args)

    params = controller.trainable()
    opt = make_optimizer(params, cfg)
    if is_residual_optimizer(opt) and (frame != "exact" or cfg.mode != "batched"):
        raise ValueError("a least-squares controller optimiser needs controller.frame=exact and mode=batched "
                         "(eq. 42/48's literal rule is no least-squares loss)")
    res = StageResult(controller.n)
    start = checkpoint.restore(controller, opt, res) if checkpoint is not None else 0

    # a member at the target trains no further, as its single run would stop there
    stopped = [len(h) < start for h in res.history]

    def reach(mse: list[float]) -> list[bool]:
        """Mark the active members at the target; True for those that reach it now."""
        now = [not s and cfg.stop_at_mse is not None and v <= cfg.stop_at_mse for s, v in zip(stopped, mse)]
        stopped[:] = [s or n for s, n in zip(stopped, now)]
        if all(stopped) and res.target_reached_unix is None:
            res.target_reached_unix = time.time()  # wall clock, for benchmarks/time_to_target.py
        return now

    def epoch_rollout(c, p, q_ref, q0, du_ref):
        ro = rollout(c, plant, q_ref, q0, n_steps, predictor=p)
        mse = pose_sq_error(_first_robot(q_ref[..., 1:n_steps + 1, :], 2), _first_robot(ro.q[..., 1:, :], 2)).mean()
        if select == "mse":
            return ro.q, ro.u_prev, ro.states, mse, mse
        u1 = _first_robot(ro.u, 2)  # its change of command beyond the reference's
        excess = u1[1:] - u1[:-1] - _first_robot(du_ref[..., 1:n_steps, :], 2)
        return ro.q, ro.u_prev, ro.states, mse, mse + smoothness_weight * (excess ** 2).sum(-1).mean()

    def window(c, p, q_m, up, st, r_ext, d_ext, moved, n=horizon):
        """The n-step (default H) rollout of the frozen model from visited poses, the controller closing
        the loop on the model's predictions: per step, the reference, the prediction and the change of
        command beyond the reference's, ``d_ext`` (none at a start, ``moved`` 0: ``up`` is the rest input)."""
        steps = []
        for j in range(n):
            u = c(c.features(q_m, r_ext[..., j + 1, :], r_ext[..., j + 2, :], up))
            q_m, st = _predict(p, plant, u, q_m, st)
            du = u - up - d_ext[..., j, :]
            steps.append((r_ext[..., j + 1, :], q_m, du * moved[..., None] if j == 0 else du))
            up = u
        return steps

    def chunk_loss(c, p, q_m, up, st, r_ext, d_ext, moved, wt):
        """The H-step loss from the visited poses of one chunk (weights ``wt``^2), and the one-step model error."""
        steps = window(c, p, q_m, up, st, r_ext, d_ext, moved)
        w2 = wt ** 2
        loss = sum((model_loss(r, qm, frame) * w2).mean() + 0.5 * smoothness_weight * ((du ** 2).sum(-1) * w2).mean()
                   for r, qm, du in steps)
        return loss, pose_sq_error(steps[0][0], steps[0][1].detach()).mean()

    def residual(c, p, q_m, up, r_ext, d_ext, moved, wt, *st):
        """The same loss as residuals of one visited pose (or a batch of them), for a
        least-squares optimiser: 0.5 |r|^2 is :func:`chunk_loss`'s term."""
        w = smoothness_weight ** 0.5
        return wt[..., None] * torch.cat(
            [t for r, qm, du in window(c, p, q_m, up, st, r_ext, d_ext, moved)
             for t in ((robot_frame_error(r, qm), w * du) if w > 0 else (robot_frame_error(r, qm),))], -1)

    lead = 1 if controller.stacked else 0
    u_ff = body_to_wheels(chord_speeds(q_ref, plant.Ts), plant.L)  # du_ref[..., m, :] = u_ff(m) - u_ff(m-1)
    du_ref = torch.cat((torch.zeros_like(u_ff[..., :1, :]), u_ff.diff(dim=-2)), -2)
    root_w = torch.ones(q0.shape[:-1], dtype=q0.dtype)  # per robot, the square root of its weight in the loss
    torch.atleast_1d(root_w)[..., :1] = q0_weight ** 0.5 if q0.dim() - lead >= 2 else 1.0  # a view, also of a 0-d

    def samples(x: torch.Tensor, core: int) -> torch.Tensor:
        """Robots and steps flattened into one axis of samples (behind the member axis)."""
        return x.reshape(x.shape[:lead] + (-1,) + x.shape[x.dim() - core:])

    through = (predictor,) if model is not None else ()
    lm_residual = residual if model is not None else (lambda c, *a: residual(c, None, *a))
    least_squares = is_residual_optimizer(opt)

    bar = tqdm(range(start, cfg.epochs), desc=f"controller/{stage}", disable=not progress, leave=False,
               dynamic_ncols=True, initial=start, total=cfg.epochs)
    for ep in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, ep)
        if cfg.mode == "batched":
            with torch.no_grad():
                q, u_prev, states, mse, score = run(epoch_rollout, q_ref, q0, du_ref)
            mse, score = controller.per_member(mse), controller.per_member(score)
            active = [not s for s in stopped]
            res.record(mse, ep, controller, cfg.keep_best, stage, active=active, score=score)
            now = reach(mse)
            for h, n in zip(res.model_history, now):
                if n:  # the weights that scored it, before this epoch's updates
                    h.append(float("nan"))
            grow = [a and not n for a, n in zip(active, now)]  # who trained this epoch
            if all(stopped):
                break
            chunks = torch.arange(n_steps).tensor_split(cfg.updates_per_epoch)
            model_sq = 0.0
            with controller.holding(list(stopped)):
                for idx in chunks:
                    # r_ext[..., j, :] = q_r(k + j) for the chunk's steps k, j = 0..H+1
                    r_ext = torch.stack([q_ref[..., idx + j, :] for j in range(horizon + 2)], -2)
                    d_ext = torch.stack([du_ref[..., idx + j, :] for j in range(horizon)], -2)
                    st = tuple(s[..., idx, :] for s in states)
                    q_i, up_i = q[..., idx, :], u_prev[..., idx, :]
                    moved = (idx > 0).to(q.dtype).expand(q_i.shape[:-1])
                    wt = root_w[..., None].expand(q_i.shape[:-1])
                    if least_squares:
                        with torch.no_grad():  # the one-step model error at the weights before the step
                            model_sq = model_sq + run(chunk_loss, q_i, up_i, st, r_ext, d_ext, moved, wt)[1] * len(idx)
                        # one reference window per sample: the shared reference broadcast over the robots
                        r_all, d_all = [x.reshape(x.shape[:lead] + (1,) * (q_i.dim() - x.dim() + 1) + x.shape[lead:])
                                        .expand(q_i.shape[:-1] + x.shape[-2:]) for x in (r_ext, d_ext)]
                        opt.step(controller, lm_residual, samples(q_i, 1), samples(up_i, 1), samples(r_all, 2),
                                 samples(d_all, 2), samples(moved, 0), samples(wt, 0), *(samples(x, 1) for x in st),
                                 frozen=through)
                        continue
                    first = []  # the one-step model error at the chunk's weights before the step

                    def closure():
                        opt.zero_grad(set_to_none=True)
                        loss, msq = run(chunk_loss, q_i, up_i, st, r_ext, d_ext, moved, wt)
                        loss.sum().backward()  # members share no weights: each gets its own gradient
                        check_finite(loss, params, stage, ep)
                        first.append(msq)
                        return loss
                    opt.step(closure)  # a closure, so torch.optim.LBFGS works here too
                    model_sq = model_sq + first[0] * len(idx)
            model_mse = controller.per_member(model_sq / n_steps)
        else:
            before = list(stopped)
            with controller.holding(before):
                mse, model_mse = _online_epoch(run, plant, q_ref, q0, n_steps, opt, frame, params, stage, ep,
                                               smoothness_weight, du_ref)
            mse, model_mse = controller.per_member(mse), controller.per_member(model_mse)
            active = [not s for s in before]
            res.record(mse, ep, controller, cfg.keep_best, stage, active=active)
            reach(mse)  # each member stops after its first epoch at the target, updates included
            grow = active
        for h, v, g in zip(res.model_history, model_mse, grow):
            if g:
                h.append(v)
        if log is not None:
            log("controller/tracking_mse", mse, ep)
            log("controller/model_mse", model_mse, ep)
        bar.set_postfix(mse=f"{min(mse):.2e}", refresh=False)
        if checkpoint is not None:
            checkpoint.after_epoch(ep, controller, opt, res)
        if all(stopped):
            break
    bar.close()
    if cfg.keep_best and res.best_state is not None:
        controller.load_state_dict(res.best_state)
    res.best_state = None
    return res


def _online_epoch(run, plant, q_ref, q0, n, opt, frame, params, stage, ep, smoothness_weight, du_ref):
    """The paper's rule: a gradient step after every control step, then the plant moves.
    Returns the first robot's tracking and model MSE over the epoch."""

    def step(c, p, q, st, up, r1, r2, d, w):  # w = 0 at k = 0: the rest input is no command
        u = c(c.features(q, r1, r2, up))
        q_m, st = _predict(p, plant, u, q, st)
        loss = model_loss(r1, q_m, frame).mean()
        if w:  # the paper's rule has no such term: no ops for it
            loss = loss + 0.5 * w * ((u - up - d) ** 2).sum(-1).mean()
        with torch.no_grad():
            q_next = plant.step(q, u)
        return loss, u, q_next, st, _first_robot(q_next, 1), _first_robot(q_m.detach(), 1)

    def epoch_mse(c, p, r, q, q_m):  # the first robot's tracking and model MSE, every step at once
        return pose_sq_error(r, q).mean(), pose_sq_error(r, q_m).mean()

    q = q0
    st = run(lambda c, p, q: () if p is None else p.initial_state(q.shape[:-1]), q0)
    u_prev = q0.new_zeros(q0.shape[:-1] + (2,))
    total, firsts = 0.0, []
    for k in range(n):
        loss, u, q, st, *first = run(lambda *a: step(*a, smoothness_weight if k else 0.0), q, st, u_prev,
                                     q_ref[..., k + 1, :], q_ref[..., k + 2, :], du_ref[..., k, :])
        opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        opt.step()
        total = total + loss.detach()
        st, q, u_prev = tuple(s.detach() for s in st), q.detach(), u.detach()
        firsts.append(first)
    # once an epoch: a non-finite step leaves non-finite weights, and so losses, after it
    check_finite(total, params, stage, ep)
    return run(epoch_mse, q_ref[..., 1:n + 1, :], *(torch.stack(x, -2) for x in zip(*firsts)))
