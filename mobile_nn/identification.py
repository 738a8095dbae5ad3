"""Offline identification of a predictor: series-parallel, then parallel (paper 3.1, 4).

Series-parallel: the measured pose q(k) is the pose input, as when the predictor runs
beside the real robot. Parallel: the model's own previous output is fed back, a free run
over the whole sequence. Both minimise eq. 14 with gradients truncated at the recurrent
state (and, in parallel, at the fed-back pose), as the paper's eq. 15-26 do.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from tqdm.auto import tqdm

from .errors import Diverged
from .models.base import Predictor
from .optim import StageConfig, check_finite, lr_at, make_optimizer
from .robot import wrap_angle
from .sgd import SGD
from .signals import ExcitationData

__all__ = ["pose_sq_error", "predictor_mse", "train_predictor", "StageResult"]


#: An MSE this large (a robot ~1 km off its path) is divergence, even while still finite.
DIVERGED_ABOVE = 1e6


def pose_sq_error(q_ref: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """(x_r - x)^2 + (y_r - y)^2 + wrap(theta_r - theta)^2 per sample (...,)."""
    d = q_ref - q
    return d[..., 0] ** 2 + d[..., 1] ** 2 + wrap_angle(d[..., 2]) ** 2


@torch.no_grad()
def predictor_mse(predictor: Predictor, data: ExcitationData, parallel: bool) -> float:
    """Mean over all patterns of the summed squared pose error (m^2 + rad^2)."""
    pred, _ = predictor.record_states(data.u, data.q, q0=data.q[..., 0, :], parallel=parallel)
    return float(pose_sq_error(data.q[..., 1:, :], pred).mean())


@dataclass
class StageResult:
    """History of a stage: per-epoch MSE of the weights at the start of that epoch."""

    history: list[float] = field(default_factory=list)
    best_epoch: int = -1
    best_mse: float = float("inf")
    final_mse: float = float("nan")
    best_state: dict | None = field(default=None, repr=False)

    def record(self, mse: float, epoch: int, module: torch.nn.Module, keep: bool, stage: str) -> None:
        """Log one epoch's MSE, measured for the weights ``module`` holds right now (so a
        snapshot taken here is of exactly the weights that scored it)."""
        if not math.isfinite(mse):
            raise Diverged(stage, epoch, f"MSE became {mse}")
        if mse > DIVERGED_ABOVE:
            raise Diverged(stage, epoch, f"MSE {mse:.3g} exceeded {DIVERGED_ABOVE:g} (m^2 + rad^2)")
        self.history.append(mse)
        if mse < self.best_mse:
            self.best_mse, self.best_epoch = mse, epoch
            if keep:
                self.best_state = copy.deepcopy(module.state_dict())


# False: L-BFGS through the Python closure even where a scripted step exists (tests compare)
SCRIPTED_LBFGS = True


def _scaled_loss(predictor: Predictor, q_true, q_pred):
    # network units (error / largest one-step increment): x, y and theta equally weighted
    e = (q_true - q_pred) / predictor.d_scale
    e = torch.cat((e[..., :2], wrap_angle(q_true[..., 2:] - q_pred[..., 2:]) / predictor.d_scale[2]), -1)
    return 0.5 * (e ** 2).sum(-1)


def loss_closure(model, params, u, q_in, state, q_t, written: bool, members: int | None = None):
    """The batched loss of ``model``'s current weights for fixed inputs, as a function that
    leaves the gradient in .grad and returns the loss (per member, (P,), for a stack of
    ``members`` = P): written out when ``written`` and the model has it (its inputs
    prepared once here, for every evaluation of an L-BFGS step), else autograd."""
    prep = model.loss_inputs(u, q_in, state, q_t) if written else None

    def f():
        if prep is None:
            q_hat, _ = model.step(u, q_in, state)
            loss = _scaled_loss(model, q_t, q_hat)
            if members is None:
                loss = loss.mean()
                loss.backward()
            else:  # members share no weights: the sum's gradient is each member's own
                loss = loss.reshape(members, -1).mean(-1)
                loss.sum().backward()
            return loss
        with torch.no_grad():  # written out: recording an autograd graph would only cost
            loss, grads = model.loss_and_grad_from(prep)
        for p, g in zip(params, grads):
            p.grad = g
        return loss
    return f


def chunk_updates(opt, loss_fn, u, q_in, state, q_t, n_chunks: int, check: Callable) -> None:
    """One optimiser step per consecutive slice of the time axis (``n_chunks`` per epoch),
    each on ``loss_fn(...)``'s gradient after ``check(loss)``."""
    for idx in torch.arange(u.shape[-2]).tensor_split(n_chunks):
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(u[..., idx, :], q_in[..., idx, :], tuple(s[..., idx, :] for s in state), q_t[..., idx, :])()
        check(loss)
        opt.step()


def train_predictor(predictor: Predictor, data: ExcitationData, cfg: StageConfig, parallel: bool,
                    stage: str, log: Callable[[str, float, int], None] | None = None,
                    progress: bool = True, checkpoint=None) -> StageResult:
    """Train ``predictor`` in place for one stage and return its MSE history.

    Args:
        predictor: the model; its parameters are updated.
        data: identification sequences.
        cfg: the stage's optimiser settings.
        parallel: False for series-parallel, True for parallel.
        stage: name used in the progress bar, logs and error messages.
        log: called as ``log(tag, value, epoch)`` once per epoch.
        checkpoint: a :class:`~mobile_nn.checkpoint.StageCheckpoint` to resume from and
            write progress to (None: no checkpoints).
    """
    res = StageResult()
    if cfg.epochs == 0:
        res.final_mse = predictor_mse(predictor, data, parallel)
        return res
    params = [p for p in predictor.parameters() if p.requires_grad]
    opt = make_optimizer(params, cfg)
    q_target = data.q[..., 1:, :]
    written = hasattr(predictor, "loss_inputs") and len(params) == len(list(predictor.parameters()))
    # written-out models with a TorchScript objective (ModifiedElman) skip the interpreter
    # in L-BFGS too; SCRIPTED_LBFGS = False forces the closure path (tests compare the two)
    scripted_lbfgs = SCRIPTED_LBFGS and written and hasattr(predictor, "objective_from")

    def loss_fn(u, q_in, state, q_t):
        return loss_closure(predictor, params, u, q_in, state, q_t, written)

    start = checkpoint.restore(predictor, opt, res) if checkpoint is not None else 0
    bar = tqdm(range(start, cfg.epochs), desc=f"predictor/{stage}", disable=not progress, leave=False,
               dynamic_ncols=True, initial=start, total=cfg.epochs)
    for ep in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, ep)
        if cfg.mode == "batched":
            pred, (q_in, *state) = predictor.record_states(data.u, data.q, q0=data.q[..., 0, :],
                                                          parallel=parallel)
            mse = float(pose_sq_error(q_target, pred).mean())
            res.record(mse, ep, predictor, cfg.keep_best, stage)
            prep = None
            if cfg.optimizer == "lbfgs" and scripted_lbfgs:
                prep = predictor.loss_inputs(data.u, q_in, tuple(state), q_target)  # None: not bipolar
            if prep is not None:
                try:  # the same step, scripted end to end (the closure path below, bit for bit)
                    opt.step_objective(predictor.objective_from(prep))
                except FloatingPointError as e:
                    raise Diverged(stage, ep, str(e)) from None
            elif cfg.optimizer == "lbfgs":
                f = loss_fn(data.u, q_in, tuple(state), q_target)

                def closure():
                    opt.zero_grad(set_to_none=True)
                    loss = f()
                    check_finite(loss, params, stage, ep)
                    return loss
                opt.step(closure)
            else:
                chunk_updates(opt, loss_fn, data.u, q_in, tuple(state), q_target, cfg.updates_per_epoch,
                              lambda loss: check_finite(loss, params, stage, ep))
        else:
            # online MSE accumulated while the weights moved: the snapshot is the end-of-epoch one
            mse = _per_pattern_epoch(predictor, data, opt, parallel, params, stage, ep)
            res.record(mse, ep, predictor, cfg.keep_best, stage)
        if log is not None:
            log(f"predictor/{stage}_mse", mse, ep)
        bar.set_postfix(mse=f"{mse:.2e}", refresh=False)
        if checkpoint is not None:
            checkpoint.after_epoch(ep, predictor, opt, res)
    bar.close()
    final = predictor_mse(predictor, data, parallel)
    if cfg.keep_best and res.best_state is not None and final > res.best_mse:
        predictor.load_state_dict(res.best_state)
        final = predictor_mse(predictor, data, parallel)
    res.best_state = None
    res.final_mse = final
    return res


def _per_pattern_epoch(predictor, data, opt, parallel, params, stage, ep) -> float:
    """The paper's rule: one gradient step after every pattern, state carried forward."""
    S, T = data.u.shape[0], data.u.shape[-2]
    fast = getattr(predictor, "fast_sgd_epoch", None)
    if fast is not None and isinstance(opt, SGD) and data.u.dim() == 3 and _plain_sgd(opt):
        # written-out gradients, no autograd graph per pattern (same rule, ~20x faster)
        out = fast(data.u, data.q, opt.param_groups[0]["lr"], parallel)
        if out is not None:
            mse, finite = out
            if not finite or not math.isfinite(mse):
                raise Diverged(stage, ep, "non-finite weights (per-pattern SGD)")
            return mse
    sq = 0.0
    for s in range(S):
        u, q = data.u[s], data.q[s]
        state = predictor.initial_state(())
        q_in = q[0]
        for k in range(T):
            if not parallel:
                q_in = q[k]
            q_hat, new_state = predictor.step(u[k], q_in, state)
            loss = _scaled_loss(predictor, q[k + 1], q_hat)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            check_finite(loss, params, stage, ep)
            opt.step()
            with torch.no_grad():
                sq += float(pose_sq_error(q[k + 1], q_hat))
            state = tuple(x.detach() for x in new_state)
            q_in = q_hat.detach()
    return sq / (S * T)


def _plain_sgd(opt) -> bool:
    g = opt.param_groups
    return len(g) == 1 and not g[0].get("momentum") and not g[0].get("weight_decay") \
        and not g[0].get("nesterov") and not g[0].get("maximize")
