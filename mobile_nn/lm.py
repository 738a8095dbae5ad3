"""Levenberg-Marquardt for least-squares training of small networks, one problem per member.

torch.optim has no Levenberg-Marquardt, and its L-BFGS runs one line search for all the
tensors it is given, so it would couple the members of a population. This optimiser is
written once, on autograd: the Jacobian of the residuals comes from
:func:`torch.func.jacrev`, and each step is a damped Gauss-Newton solve. The update is a
pure function of one member's parameters; a population runs it under ``vmap``, so every
member gets its own damping, its own accept/reject and its own solve, in one batched call.
It is the classic trainer of small networks in system identification (MATLAB's
``trainlm``, Nørgaard's NNSYSID)."""
from __future__ import annotations

import math
from typing import Callable

import torch
from torch.func import functional_call, jacfwd, jacrev, vmap

from .members import Members, Apply

__all__ = ["LevenbergMarquardt"]


class LevenbergMarquardt:
    """Minimises 0.5 |r(theta)|^2 for a residual function r of a model's parameters.

    Each :meth:`step` linearises r at theta, solves
    ``(J^T J + damping * diag(J^T J)) delta = -J^T r`` (Marquardt's scaling), and accepts
    theta + lr * delta only if it lowers the loss; the damping then shrinks by
    ``decrease``, otherwise it grows by ``increase`` (bounded by ``damping_min/max``).

    Args:
        params: the tensors it updates (a population's stacked ones, or one model's).
        lr: scale of the accepted step (1: the full Gauss-Newton-Levenberg step).
        damping: initial damping.
        increase, decrease: damping factors after a rejected / accepted step.
        damping_min, damping_max: bounds of the damping."""

    #: the trainers hand it residuals instead of a loss
    needs_residuals = True

    def __init__(self, params, lr: float = 1.0, damping: float = 1e-2, increase: float = 10.0,
                 decrease: float = 0.3, damping_min: float = 1e-9, damping_max: float = 1e9):
        for name, v in (("lr", lr), ("damping", damping), ("increase", increase), ("decrease", decrease),
                        ("damping_min", damping_min), ("damping_max", damping_max)):
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if not decrease < 1.0:
            raise ValueError(f"decrease must be < 1, got {decrease!r}")
        if not increase > 1.0:
            raise ValueError(f"increase must be > 1, got {increase!r}")
        if not damping_min <= damping_max:
            raise ValueError(f"damping_min must be <= damping_max, got {damping_min!r} > {damping_max!r}")
        if not damping_min <= damping <= damping_max:
            raise ValueError(f"damping must lie in [damping_min, damping_max] = [{damping_min!r}, {damping_max!r}], "
                             f"got {damping!r}")
        self.params = list(params)
        self.param_groups = [{"lr": float(lr)}]  # the trainers' schedules set lr here, as for torch.optim
        self.damping, self.increase, self.decrease = float(damping), float(increase), float(decrease)
        self.bounds = (float(damping_min), float(damping_max))
        self.lam: torch.Tensor | None = None
        self.reverse: bool | None = None

    def state_dict(self) -> dict:
        return {"lam": self.lam, "lr": self.param_groups[0]["lr"]}

    def load_state_dict(self, state: dict) -> None:
        self.lam = state["lam"]
        self.param_groups[0]["lr"] = state["lr"]

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Nothing to clear: no gradients are accumulated in .grad."""

    @torch.no_grad()
    def step(self, members: Members, residual: Callable, *args, frozen: tuple[Members, ...] = ()) -> torch.Tensor:
        """One step for every member.

        Args:
            members: the model(s) to update in place.
            residual: ``residual(model, *frozen_models, *samples)`` -> (N, k), the
                residuals of N samples (of one sample, (k,), for inputs without the sample
                axis); the loss is the mean over samples of 0.5 |r|^2.
            frozen: models the residual runs through but this step does not change (the
                controller's frozen predictor), paired member by member.
            args: the samples' inputs, each with the samples on its first axis (a
                population's on its second, behind the member dimension).

        When a sample has fewer residuals k than there are parameters, each sample's
        Jacobian rows come from reverse mode (:func:`torch.func.jacrev`, k backward rows)
        vmapped over the samples; otherwise from forward mode over the whole batch
        (:func:`torch.func.jacfwd`, one tangent per parameter). Either gives the residuals
        too, so one forward pass is saved. The choice is made at the first step: an
        optimiser serves one residual function. Returns the loss per member after the step."""
        names = [k for k, v in members.params.items() if v.requires_grad]
        if self.lam is None:
            shape = (members.n,) if members.stacked else ()
            self.lam = torch.full(shape, self.damping, dtype=members.params[names[0]].dtype)
        lr, (lo, hi) = self.param_groups[0]["lr"], self.bounds
        wrapper = Apply([members.module, *[f.module for f in frozen]])

        def update(theta: dict, fixed: dict, lam: torch.Tensor, *a):
            consts = {**{"m.0." + k: v for k, v in theta.items() if k not in names}, **fixed}

            def r(p: dict, *sample) -> torch.Tensor:
                states = {**{"m.0." + k: v for k, v in p.items()}, **consts}
                return functional_call(wrapper, states, (residual, *sample), strict=False)

            p0 = {k: theta[k] for k in names}
            if self.reverse is None:  # fewer residuals a sample than parameters: reverse mode (once per problem)
                self.reverse = r(p0, *a).shape[-1] < sum(v.numel() for v in p0.values())
            both = lambda p, *sample: (r(p, *sample),) * 2  # noqa: E731  (the residuals come with their Jacobian)
            if self.reverse:
                J, r0 = vmap(jacrev(both, has_aux=True), in_dims=(None, *[0] * len(a)))(p0, *a)  # (N, k, *shape)
            else:
                J, r0 = jacfwd(both, has_aux=True)(p0, *a)
            f0 = 0.5 * (r0 ** 2).sum(-1).mean()  # r0: (N, k)
            r0 = r0.reshape(-1)
            Jf = torch.cat([J[k].reshape(r0.shape[0], -1) for k in names], 1)
            A = Jf.mT @ Jf
            d = A.diagonal()
            d = torch.maximum(d, 1e-12 * d.max() + torch.finfo(d.dtype).tiny)
            delta = torch.linalg.solve(A + torch.diag_embed(lam * d), -(Jf.mT @ r0))
            new, o = {}, 0
            for k in names:
                n = p0[k].numel()
                new[k] = p0[k] + lr * delta[o:o + n].reshape(p0[k].shape)
                o += n
            f1 = 0.5 * (r(new, *a) ** 2).sum(-1).mean()
            ok = f1 < f0  # a NaN trial is never accepted
            out = {k: torch.where(ok, new[k], p0[k]) for k in names}
            lam = torch.where(ok, lam * self.decrease, lam * self.increase).clamp(lo, hi)
            return out, lam, torch.where(ok, f1, f0)

        theta = {k: v.detach() for k, v in {**members.params, **members.buffers}.items()}
        fixed = {f"m.{i + 1}.{k}": v.detach() for i, f in enumerate(frozen)
                 for k, v in {**f.params, **f.buffers}.items()}
        out, self.lam, loss = (vmap(update) if members.stacked else update)(theta, fixed, self.lam, *args)
        for k in names:
            members.params[k].copy_(out[k])
        return loss
