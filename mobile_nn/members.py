"""One model, or a population of models of one architecture, behind one interface.

The trainers are written for one model, as a function ``fn(model, *args)``. A population
of P independently seeded models runs it under :func:`torch.func.vmap` with the members'
tensors stacked on a leading dimension (``stack_module_state`` + ``functional_call``, the
PyTorch model-ensembling recipe). A single run is not stacked: ``fn`` gets the module itself.
"""
from __future__ import annotations

import contextlib
import copy
from typing import Any, Callable, Sequence

import torch
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

__all__ = ["Members", "call", "Apply"]


class Apply(nn.Module):
    """Holds the template modules, so that :func:`functional_call` can swap any of their
    tensors for a member's while an arbitrary function of them runs (``forward`` alone
    would not do: the trainers call ``step``, ``features`` and ``initial_state`` too)."""

    def __init__(self, modules: Sequence[nn.Module]):
        super().__init__()
        self.m = nn.ModuleList(modules)

    def forward(self, fn, *args):
        return fn(*self.m, *args)


class Members:
    """P models of one architecture (P = 1: a plain single model).

    Args:
        models: the members, built with their own seeds. With ``stacked`` False there must
            be exactly one, and its own parameters are trained in place.
        stacked: stack the members' tensors on a leading dimension (a population)."""

    def __init__(self, models: Sequence[nn.Module], stacked: bool | None = None):
        models = list(models)
        self.stacked = len(models) > 1 if stacked is None else bool(stacked)
        if not self.stacked and len(models) != 1:
            raise ValueError("an unstacked Members holds exactly one model")
        self.n = len(models)
        self.module = models[0] if not self.stacked else copy.deepcopy(models[0])
        if self.stacked:
            params, self.buffers = stack_module_state(models)
            # stack_module_state's leaves follow each member's requires_grad
            self.params = {k: v.detach().requires_grad_(models[0].get_parameter(k).requires_grad)
                           for k, v in params.items()}
        else:
            self.params, self.buffers = dict(self.module.named_parameters()), dict(self.module.named_buffers())

    def parameters(self) -> list[torch.Tensor]:
        """The tensors an optimiser updates (stacked (P, ...) in a population)."""
        return list(self.params.values())

    def trainable(self) -> list[torch.Tensor]:
        return [p for p in self.params.values() if p.requires_grad]

    def freeze(self) -> None:
        for p in self.params.values():
            p.requires_grad_(False)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Parameters and buffers (stacked in a population), detached clones."""
        return {k: v.detach().clone() for k, v in {**self.params, **self.buffers}.items()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            for k, v in {**self.params, **self.buffers}.items():
                v.copy_(state[k])

    def member(self, i: int) -> nn.Module:
        """Member i as a plain module (a copy in a population; the model itself otherwise)."""
        if not self.stacked:
            return self.module
        m = copy.deepcopy(self.module)
        with torch.no_grad():
            for k, v in {**self.params, **self.buffers}.items():
                m.get_parameter(k).copy_(v[i]) if k in self.params else m.get_buffer(k).copy_(v[i])
        return m

    def per_member(self, x: torch.Tensor) -> list[float]:
        """A per-member result ((P,) stacked, () otherwise) as a list of floats."""
        return [float(v) for v in x.detach().reshape(-1)]

    def mean(self, x: torch.Tensor) -> list[float]:
        """Per-member mean of ``x`` over everything but the member dimension."""
        return self.per_member(x.reshape(self.n, -1).mean(-1) if self.stacked else x.mean())

    def take(self, snapshot: dict[str, torch.Tensor], which: torch.Tensor) -> dict[str, torch.Tensor]:
        """``snapshot`` with the members where ``which`` (P,) bool is set replaced by the
        current state (keep-best bookkeeping per member)."""
        cur = self.state_dict()
        if not self.stacked:
            return cur if bool(which.reshape(())) else snapshot
        return {k: torch.where(which.reshape((-1,) + (1,) * (v.dim() - 1)), cur[k], v) for k, v in snapshot.items()}

    @contextlib.contextmanager
    def holding(self, which: Sequence[bool]):
        """The members where ``which`` is set leave the block with the weights they entered
        it with (members that have stopped training, in a population still training others)."""
        frozen = self.state_dict() if any(which) else None
        yield
        if frozen is not None:
            self.load_state_dict(self.take(frozen, torch.tensor([not w for w in which])))

    def metadata(self) -> dict[str, Any]:
        return self.module.metadata() if hasattr(self.module, "metadata") else {}


def call(fn: Callable, members: Sequence[Members], *args, in_dims: Sequence[int | None] | int | None = 0):
    """``fn(*models, *args)`` for every member of ``members`` (all stacked, or all single).

    Stacked: ``vmap`` over the members' tensors and over ``args`` along ``in_dims`` (0: a
    member dimension in front, None: shared), the result with the member dimension in
    front. Single: a plain call."""
    if not members[0].stacked:
        return fn(*[m.module for m in members], *args)
    if isinstance(in_dims, int) or in_dims is None:
        in_dims = (in_dims,) * len(args)
    wrapper = Apply([m.module for m in members])
    states = {f"m.{i}.{k}": v for i, m in enumerate(members) for k, v in {**m.params, **m.buffers}.items()}
    pure = lambda states, *a: functional_call(wrapper, states, (fn, *a), strict=False)  # noqa: E731
    return vmap(pure, in_dims=(0, *in_dims))(states, *args)
