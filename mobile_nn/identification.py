"""Offline identification of a predictor: series-parallel, then parallel (paper 3.1, 4).

Series-parallel: the measured pose q(k) is the pose input, as beside the real robot. Parallel: the model's own previous
output is fed back (a free run). Both minimise eq. 14 with gradients truncated at the recurrent state (and the fed-back
pose), as eq. 15-26 do: the states are recorded in a no-gradient pass and then treated as inputs. The trainer is written
for one model; :func:`mobile_nn.members.call` runs it for every member of a population (``vmap`` over stacked
weights)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from tqdm.auto import tqdm

from .errors import Diverged
from .members import Members, call
from .optim import StageConfig, check_finite, is_residual_optimizer, lr_at, make_optimizer
from .robot import wrap_angle
from .signals import ExcitationData

__all__ = ["pose_sq_error", "predictor_mse", "h_step_mse", "train_predictor", "StageResult", "scaled_error"]


#: An MSE this large (a robot ~1 km off its path) is divergence, even while still finite.
DIVERGED_ABOVE = 1e6


def pose_sq_error(q_ref: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """(x_r - x)^2 + (y_r - y)^2 + wrap(theta_r - theta)^2 per sample (...,)."""
    d = q_ref - q
    return d[..., 0] ** 2 + d[..., 1] ** 2 + wrap_angle(d[..., 2]) ** 2


def scaled_error(predictor, q_true: torch.Tensor, q_pred: torch.Tensor, units: str = "network") -> torch.Tensor:
    """The pose error, the heading's wrapped: in ``network`` units (over the largest one-step
    increment), so that x, y and theta weigh equally in eq. 14, or ``physical`` (m, rad)."""
    d = q_true - q_pred
    d = torch.cat((d[..., :2], wrap_angle(d[..., 2:])), -1)
    return d / predictor.d_scale if units == "network" else d


def _loss(predictor, u, q_in, state, q_t, units="network") -> torch.Tensor:
    """Eq. 14, mean over the patterns."""
    return 0.5 * (_residual(predictor, u, q_in, *state, q_t, units=units) ** 2).sum(-1).mean()


def _residual(predictor, u, q_in, *state_and_target, units="network") -> torch.Tensor:
    """One pattern's residual, whose 0.5 |r|^2 averaged over patterns is :func:`_loss`
    (for Levenberg-Marquardt, truncated gradient)."""
    *state, q_t = state_and_target
    q_hat, _ = predictor.step(u, q_in, tuple(state))
    return scaled_error(predictor, q_t, q_hat, units)


def _sequence_errors(predictor, u, q, parallel: bool, units="network") -> torch.Tensor:
    """Every pattern's error of whole sequences (..., T, 3), differentiable through the
    recurrence (and, in parallel, the fed-back pose): the full gradient of eq. 14."""
    pred, _ = _record(predictor, u, q, parallel)
    return scaled_error(predictor, q[..., 1:, :], pred, units)


def _record(predictor, u, q, parallel: bool):
    return predictor.record_states(u, q, q0=q[..., 0, :], parallel=parallel)


@torch.no_grad()
def predictor_mse(members: Members, data: ExcitationData, parallel: bool) -> torch.Tensor:
    """Mean over all patterns of the summed squared pose error (m^2 + rad^2), per member."""
    def mse(p, u, q):
        pred, _ = _record(p, u, q, parallel)
        return pose_sq_error(q[..., 1:, :], pred).mean()
    return call(mse, [members], data.u, data.q)


@torch.no_grad()
def h_step_mse(members: Members, data: ExcitationData, horizon: int = 10) -> torch.Tensor:
    """Per member, the free run's squared pose error, averaged over every start k and the
    ``horizon`` steps after it: from q(k) and the context state reached beside the robot,
    fed its own output (what an H-step controller loss and online adaptation rely on)."""
    def mse(p, u, q):
        _, (q_in, *state) = _record(p, u, q, False)
        K = u.shape[-2] - horizon + 1
        q_k, st = q[..., :K, :], tuple(s[..., :K, :] for s in state)
        err = 0.0
        for j in range(horizon):
            q_k, st = p.step(u[..., j:j + K, :], q_k, st)
            err = err + pose_sq_error(q[..., j + 1:j + 1 + K, :], q_k).mean()
        return err / horizon
    return call(mse, [members], data.u, data.q)


@dataclass
class StageResult:
    """A stage's history, per member: the MSE of the weights at the start of each epoch; the best score."""

    n: int = 1
    history: list[list[float]] = field(default_factory=list)
    best_epoch: list[int] = field(default_factory=list)
    best_mse: list[float] = field(default_factory=list)
    final_mse: list[float] = field(default_factory=list)
    model_history: list[list[float]] = field(default_factory=list)
    best_state: dict | None = field(default=None, repr=False)
    target_reached_unix: float | None = None

    def __post_init__(self):
        self.history = self.history or [[] for _ in range(self.n)]
        self.model_history = self.model_history or [[] for _ in range(self.n)]
        self.best_epoch = self.best_epoch or [-1] * self.n
        self.best_mse = self.best_mse or [math.inf] * self.n

    def record(self, mse: list[float], epoch: int, members: Members, keep: bool, stage: str,
               active: list[bool] | None = None, score: list[float] | None = None) -> None:
        """Log one epoch's MSE per member, of the weights ``members`` hold now (a snapshot
        taken here is of exactly the weights that scored it; the best: lowest ``score``); not ``active``: skipped."""
        active, score = active or [True] * self.n, mse if score is None else score
        for i, v in enumerate(mse):
            who = f" (member {i})" if self.n > 1 else ""
            if active[i] and not math.isfinite(v):
                raise Diverged(stage, epoch, f"MSE became {v}{who}")
            if active[i] and v > DIVERGED_ABOVE:
                raise Diverged(stage, epoch, f"MSE {v:.3g} exceeded {DIVERGED_ABOVE:g} (m^2 + rad^2){who}")
        better = [a and v < b for v, b, a in zip(score, self.best_mse, active)]
        for i, v in enumerate(mse):
            if active[i]:
                self.history[i].append(v)
            if better[i]:
                self.best_mse[i], self.best_epoch[i] = score[i], epoch
        if keep and any(better):
            mask = torch.tensor(better)
            self.best_state = members.take(self.best_state, mask) if self.best_state else members.state_dict()

    def restore_best(self, members: Members, final: list[float]) -> bool:
        """Load the best epoch's weights into the members whose final MSE is worse."""
        worse = [f > b for f, b in zip(final, self.best_mse)]
        if self.best_state is None or not any(worse):
            return False
        members.load_state_dict(members.take(self.best_state, torch.tensor([not w for w in worse])))
        return True


def train_predictor(members: Members, data: ExcitationData, cfg: StageConfig, parallel: bool,
                    stage: str, log: Callable[[str, list[float], int], None] | None = None,
                    progress: bool = True, checkpoint=None) -> StageResult:
    """Train the predictor(s) in place for one stage and return the MSE history.

    Args:
        members: the predictor, or a population of them; their parameters are updated.
        data: identification sequences (a population's with the member dimension in front).
        cfg: the stage's optimiser settings.
        parallel: False for series-parallel, True for parallel.
        stage: name used in the progress bar, logs and error messages.
        log: called as ``log(tag, values per member, epoch)`` once per epoch.
        checkpoint: a :class:`~mobile_nn.checkpoint.StageCheckpoint` to resume from and
            write progress to (None: no checkpoints)."""
    res = StageResult(members.n)
    if cfg.epochs == 0:
        res.final_mse = members.per_member(predictor_mse(members, data, parallel))
        return res
    params = members.trainable()
    opt = make_optimizer(params, cfg)
    if members.stacked and isinstance(opt, torch.optim.LBFGS):
        raise ValueError(f"{stage}: torch.optim.LBFGS runs one line search for all members of a population; "
                         f"use mobile_nn.lm.LevenbergMarquardt or a first-order optimiser")
    q_t = data.q[..., 1:, :]
    start = checkpoint.restore(members, opt, res) if checkpoint is not None else 0

    def stale(ep: int) -> list[bool]:  # the members whose best epoch is cfg.patience or more behind ep
        return [cfg.patience is not None and bool(h) and ep - b >= cfg.patience
                for h, b in zip(res.history, res.best_epoch)]
    stopped = stale(start - 1)  # a stopped member's weights stay as they are, as its single run ends
    bar = tqdm(range(start, cfg.epochs), desc=f"predictor/{stage}", disable=not progress, leave=False,
               dynamic_ncols=True, initial=start, total=cfg.epochs)
    for ep in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, ep)
        if cfg.mode == "batched":
            with torch.no_grad():
                pred, (q_in, *state) = call(lambda p, u, q: _record(p, u, q, parallel), [members], data.u, data.q)
                mse = members.mean(pose_sq_error(q_t, pred))
            res.record(mse, ep, members, cfg.keep_best, stage, active=[not s for s in stopped])
            stopped = stale(ep)
            if not all(stopped):
                with members.holding(stopped):
                    _batched_updates(members, data, cfg, opt, parallel, params, stage, ep, q_in, state)
        else:
            # online MSE accumulated while the weights moved: the snapshot is the end-of-epoch one
            with members.holding(stopped):
                mse = _per_pattern_epoch(members, data, opt, parallel, params, stage, ep, cfg.error_units)
            res.record(mse, ep, members, cfg.keep_best, stage, active=[not s for s in stopped])
            stopped = stale(ep)
        if log is not None:
            log(f"predictor/{stage}_mse", mse, ep)
        bar.set_postfix(mse=f"{min(mse):.2e}", refresh=False)
        if checkpoint is not None:
            checkpoint.after_epoch(ep, members, opt, res)
        if all(stopped):
            break
    bar.close()
    final = members.per_member(predictor_mse(members, data, parallel))
    if cfg.keep_best and res.restore_best(members, final):
        final = members.per_member(predictor_mse(members, data, parallel))
    res.best_state, res.final_mse = None, final
    return res


def _batched_updates(members: Members, data, cfg: StageConfig, opt, parallel, params, stage, ep, q_in, state):
    """One epoch's ``updates_per_epoch`` steps on every pattern's loss (the recorded pose
    inputs and states ``q_in``, ``state`` are inputs with the truncated gradient)."""
    if cfg.gradient == "full":
        return _full_gradient_updates(members, data, cfg, opt, parallel, params, stage, ep)
    q_t = data.q[..., 1:, :]
    if is_residual_optimizer(opt):
        flat = [x.flatten(-3, -2) for x in (data.u, q_in, *state, q_t)]  # one axis of patterns
        for _ in range(cfg.updates_per_epoch):
            opt.step(members, lambda p, *a: _residual(p, *a, units=cfg.error_units), *flat)
        return
    for idx in torch.arange(data.u.shape[-2]).tensor_split(cfg.updates_per_epoch):
        args = (data.u[..., idx, :], q_in[..., idx, :], tuple(s[..., idx, :] for s in state), q_t[..., idx, :])

        def closure():
            opt.zero_grad(set_to_none=True)
            loss = call(lambda p, *a: _loss(p, *a, units=cfg.error_units), [members], *args)
            loss.sum().backward()  # members share no weights: each gets its own gradient
            check_finite(loss, params, stage, ep)
            return loss
        opt.step(closure)


def _full_gradient_updates(members: Members, data, cfg: StageConfig, opt, parallel, params, stage, ep) -> None:
    """``updates_per_epoch`` steps on the full-gradient loss: Levenberg-Marquardt on every
    sequence's residuals, or a gradient optimiser on consecutive chunks of the sequences."""
    err = lambda p, u, q: _sequence_errors(p, u, q, parallel, cfg.error_units)  # noqa: E731
    if is_residual_optimizer(opt):
        for _ in range(cfg.updates_per_epoch):
            opt.step(members, lambda p, u, q: err(p, u, q).flatten(-2), data.u, data.q)
        return
    for idx in torch.arange(data.u.shape[-3]).tensor_split(min(cfg.updates_per_epoch, data.u.shape[-3])):
        def closure():
            opt.zero_grad(set_to_none=True)
            loss = call(lambda p, u, q: 0.5 * (err(p, u, q) ** 2).sum(-1).mean(), [members],
                        data.u[..., idx, :, :], data.q[..., idx, :, :])
            loss.sum().backward()
            check_finite(loss, params, stage, ep)
            return loss
        opt.step(closure)


def _per_pattern_epoch(members: Members, data, opt, parallel, params, stage, ep, units) -> list[float]:
    """The paper's rule: one gradient step after every pattern, state carried forward."""
    S, T = data.u.shape[-3], data.u.shape[-2]

    def step(p, u, q_in, state, q_next):
        q_hat, new_state = p.step(u, q_in, state)
        return 0.5 * (scaled_error(p, q_next, q_hat, units) ** 2).sum(-1), q_hat, new_state

    sq, total = 0.0, 0.0
    for s in range(S):
        u, q = data.u[..., s, :, :], data.q[..., s, :, :]
        state = call(lambda p, q0: p.initial_state(q0.shape[:-1]), [members], q[..., 0, :])
        q_in, q_hats = q[..., 0, :], []
        for k in range(T):
            if not parallel:
                q_in = q[..., k, :]
            loss, q_hat, new_state = call(step, [members], u[..., k, :], q_in, state, q[..., k + 1, :])
            opt.zero_grad(set_to_none=True)
            loss.sum().backward()
            opt.step()
            total = total + loss.detach()
            state = tuple(x.detach() for x in new_state)
            q_in = q_hat.detach()
            q_hats.append(q_in)
        # once a sequence: a non-finite step leaves non-finite weights, and so losses, after it
        check_finite(total, params, stage, ep)
        sq = sq + pose_sq_error(q[..., 1:, :], torch.stack(q_hats, -2)).sum(-1)  # the sequence's steps at once
    return members.per_member(sq / (S * T))
