"""N networks of one architecture as one module: parameters stacked over a leading
member dimension P, evaluated by batched matmuls.

Used to train a population of independently seeded models in one pass per step. Every
operation is the one the single model runs, in the same order, with the member dimension
in front: the matmuls become batched matmuls over P (each member's product has the shape
the single model's has), biases and context gains are broadcast per member, and the
elementwise maths is the single model's own code (its methods are called on this module,
which carries the same buffer names). So member i computes what model i alone computes,
bit for bit (tests/test_population.py checks it end to end).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from .base import Predictor, State
from .elman import ModifiedElman, _context_recurrence, _free_run, _sp_loss_grad
from .mlp import MLPController

__all__ = ["StackedElman", "StackedMLP", "stackable"]

_SHARED = ("u_centre", "u_scale", "d_scale", "q_centre", "q_scale", "d_scale2")


def stackable(predictors: Sequence[nn.Module], controllers: Sequence[nn.Module]) -> str | None:
    """None if these members can be stacked, else the reason they cannot."""
    if not all(type(p) is ModifiedElman for p in predictors):
        return "the predictor is not the modified Elman network"
    if not all(type(c) is MLPController for c in controllers):
        return "the controller is not the MLP"
    for group in (predictors, controllers):
        m0 = group[0]
        if any(m.metadata() != m0.metadata() for m in group):
            return "the members differ in architecture or scaling"
    return None


class _Stacked(nn.Module):
    """Shared machinery: stacking members, per-member broadcasting, unstacking."""

    _params: tuple[str, ...] = ()
    _vectors: tuple[str, ...] = ()  # per-member vectors kept as (P, 1, k) for broadcasting
    _meta: tuple[str, ...] = ()  # architecture attributes, the same for every member (see stackable)

    def __init__(self, members: Sequence[nn.Module]):
        super().__init__()
        m0 = members[0]
        for name in self._meta + ("act",):
            setattr(self, name, getattr(m0, name))
        self.P = len(members)
        for name in self._params:
            w = torch.stack([getattr(m, name).detach() for m in members])
            if name in self._vectors:
                w = w[:, None, :]
            self.register_parameter(name, nn.Parameter(w.clone()))
        for name in _SHARED:
            if hasattr(m0, name):
                b = getattr(m0, name)
                if any(not torch.equal(getattr(m, name), b) for m in members):
                    raise ValueError(f"members differ in {name}; they cannot be stacked")
                self.register_buffer(name, b.clone())

    def _mm(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """x (P, ..., n) @ w (P, n, k), one (M, n) @ (n, k) product per member."""
        shape = x.shape
        return (x.reshape(self.P, -1, shape[-1]) @ w).reshape(*shape[:-1], w.shape[-1])

    def _pm(self, v: torch.Tensor, ndim: int) -> torch.Tensor:
        """A per-member (P, 1, k) vector shaped to broadcast against a (P, ..., k) tensor."""
        return v.reshape(self.P, *([1] * (ndim - 2)), v.shape[-1])

    def member_state(self, i: int, tensors: dict | None = None) -> dict:
        """Member i's parameters under the single model's names and shapes (of ``tensors``,
        stacked like the parameters, e.g. a snapshot of them; default: the parameters)."""
        src = tensors if tensors is not None else {name: getattr(self, name) for name in self._params}
        return {name: (src[name][i, 0] if name in self._vectors else src[name][i]).detach().clone()
                for name in self._params}

    @torch.no_grad()
    def load_member(self, i: int, state: dict) -> None:
        for name in self._params:
            p = getattr(self, name)
            if name in self._vectors:
                p[i, 0].copy_(state[name])
            else:
                p[i].copy_(state[name])

    @torch.no_grad()
    def unstack_into(self, members: Sequence[nn.Module]) -> None:
        for i, m in enumerate(members):
            for name, w in self.member_state(i).items():
                getattr(m, name).copy_(w)


class StackedElman(_Stacked):
    """P :class:`~mobile_nn.models.elman.ModifiedElman` networks (alpha, beta per member)."""

    _params = ("VH", "VC", "Vb", "W", "Wb")
    _vectors = ("Vb", "Wb")
    _meta = ("hidden", "act_name", "target", "features_kind")

    def __init__(self, members: Sequence[ModifiedElman]):
        super().__init__(members)
        self.register_buffer("alpha", torch.stack([m.alpha for m in members])[:, None, :].clone())
        self.register_buffer("beta", torch.stack([m.beta for m in members])[:, None, :].clone())

    # the single model's elementwise maths, run on this module's (shared) scaling buffers
    inputs = ModifiedElman.inputs
    decode = ModifiedElman.decode

    def initial_state(self, batch_shape) -> State:
        """Zeros for ``batch_shape`` = (P, ...): the member dimension included."""
        z = self.VC.new_zeros(tuple(batch_shape) + (self.hidden,))
        return (z, z)

    def step(self, u, q_in, state: State):
        hco_prev, h_prev = state
        nd = hco_prev.dim()
        hco = self._pm(self.alpha, nd) * hco_prev + self._pm(self.beta, nd) * h_prev
        net = self._mm(self.inputs(u, q_in), self.VH.mT) + self._mm(hco, self.VC.mT) - self._pm(self.Vb, nd)
        h = self.act(net)
        O = self._mm(h, self.W.mT) - self._pm(self.Wb, nd)
        return self.decode(O, q_in), (hco, h)

    def loss_inputs(self, u, q_in, state: State, q_target):
        """:meth:`ModifiedElman.loss_inputs` for every member."""
        if self.act_name != "bipolar":
            return None
        hco_prev, h_prev = state
        nd = hco_prev.dim()
        hco = self._pm(self.alpha, nd) * hco_prev + self._pm(self.beta, nd) * h_prev
        G = self.inputs(u, q_in)
        base, s = (q_in, self.d_scale) if self.target == "increment" else (self.q_centre.expand_as(q_in),
                                                                            self.q_scale)
        return [t.reshape(self.P, -1, t.shape[-1]) for t in (G, hco, base, q_target)], s

    def loss_and_grad_from(self, inputs):
        """:meth:`ModifiedElman.loss_and_grad_from` for every member: losses (P,), gradients."""
        flat, s = inputs
        out = _sp_loss_grad(*flat, self.VH, self.VC, self.Vb, self.W, self.Wb, self.d_scale, s)
        return out[0], list(out[1:])

    @torch.no_grad()
    def record_states(self, u, q, q0=None, parallel=False):
        """As :meth:`ModifiedElman.record_states`, for tensors with the member dimension
        in front: u (P, B, T, 2), q (P, B, T+1, 3)."""
        if parallel and ModifiedElman._scripted_free_run(self):
            nd = q0.dim()
            preds, ins, hcos, hs = _free_run(u, q0, self.VH.mT, self.VC.mT, self._pm(self.Vb, nd), self.W.mT,
                                             self._pm(self.Wb, nd), self._pm(self.alpha, nd),
                                             self._pm(self.beta, nd), self.u_centre, self.u_scale,
                                             self.q_centre, self.q_scale, self.d_scale)
            return preds, [ins, hcos, hs]
        if parallel or self.act_name != "bipolar":
            return Predictor.record_states(self, u, q, q0=q0, parallel=parallel)
        T = u.shape[-2]
        q_in = q[..., :T, :]
        nd = u.dim()
        pre = 0.5 * (self._mm(self.inputs(u, q_in), self.VH.mT) - self._pm(self.Vb, nd))
        vc_half = 0.5 * self.VC.mT
        hco_all, h_before, h_all = _context_recurrence(pre, vc_half, self.alpha, self.beta)
        preds = self.decode(self._mm(h_all, self.W.mT) - self._pm(self.Wb, nd), q_in)
        return preds, [q_in, hco_all, h_before]


class StackedMLP(_Stacked):
    """P :class:`~mobile_nn.models.mlp.MLPController` networks."""

    _params = ("V", "Vb", "W", "Wb")
    _vectors = ("Vb", "Wb")
    _meta = ("hidden", "inputs_kind", "act_name", "n_inputs")

    features = MLPController.features

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        nd = z.dim()
        hc = self.act(self._mm(z, self.V.mT) - self._pm(self.Vb, nd))
        uff = self._mm(hc, self.W.mT) - self._pm(self.Wb, nd)
        return self.u_centre + self.u_scale * uff
