"""The modified Elman network of eq. 10-13 (figure 3): the position and orientation predictor."""
from __future__ import annotations

import math
from typing import List, Sequence, Tuple

import torch
from torch import nn

from ..scaling import Scaling
from .base import Predictor, State, get_activation, mm1, register_scaling, script, script_class, uniform_

__all__ = ["ModifiedElman", "pose_features"]

FEATURES = {"pose": 3, "trig": 4}


def pose_features(q: torch.Tensor, qc: torch.Tensor, qs: torch.Tensor, kind: str) -> torch.Tensor:
    """Scaled pose inputs (centre ``qc``, scale ``qs``): ``pose`` = (x, y, theta) as in the
    paper; ``trig`` = (x, y, cos theta, sin theta), which is periodic in the heading and so
    does not extrapolate when theta winds up (circles, long runs)."""
    if kind == "pose":
        return (q - qc) / qs
    xy = (q[..., :2] - qc[:2]) / qs[:2]
    return torch.cat((xy, torch.cos(q[..., 2:3]), torch.sin(q[..., 2:3])), dim=-1)


class ModifiedElman(Predictor):
    """Elman network with self-connected context units (eq. 12):

        hco(k) = alpha * hco(k-1) + beta * h(k-1)
        h(k)   = F(VH G(k) + VC hco(k) - Vb)        (bias input -1, eq. 13)
        O(k)   = W h(k) - Wb                         (linear outputs, eq. 11)

    with G = [VR, VL, pose features] scaled. alpha and beta are drawn once and kept fixed
    (buffers, saved with the weights).

    Args:
        scaling: unit conversions (from the excitation design).
        hidden: hidden (= context) units, paper 6.
        activation: ``bipolar`` (2/(1+e^-x)-1), ``logistic`` or ``tanh``.
        target: ``increment`` predicts q(k+1) - q(k) (works); ``absolute`` predicts q(k+1)
            itself (the paper's literal form, whose u-Jacobian comes out wrong).
        features: ``pose`` (paper, 5 inputs) or ``trig`` (6 inputs, cos/sin of theta).
        alpha_range: interval alpha is drawn from (paper: (0, 1)); [0, 0] is a plain Elman net.
        beta_range: interval beta is drawn from (paper: (0, 1)).
        context_gain_max: cap on beta / (1 - alpha), the steady-state gain from hidden to
            context units; None leaves the paper's free draw (gains of ~100 occur).
        init_scale: weights start ~ U(-init_scale, init_scale).
        generator: the RNG for weights and alpha/beta.
    """

    def __init__(self, scaling: Scaling, hidden: int = 6, activation: str = "bipolar",
                 target: str = "increment", features: str = "pose",
                 alpha_range: Sequence[float] = (0.0, 1.0), beta_range: Sequence[float] = (0.0, 1.0),
                 context_gain_max: float | None = 2.0, init_scale: float = 0.5,
                 generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64,
                 name: str = "elman"):
        super().__init__()
        if int(hidden) < 1:
            raise ValueError(f"predictor.hidden must be >= 1, got {hidden!r}")
        if target not in ("increment", "absolute"):
            raise ValueError(f"predictor.target must be 'increment' or 'absolute', got {target!r}")
        if features not in FEATURES:
            raise ValueError(f"predictor.features must be one of {list(FEATURES)}, got {features!r}")
        a0, a1 = (float(v) for v in alpha_range)
        b0, b1 = (float(v) for v in beta_range)
        if not (0.0 <= a0 <= a1 <= 1.0):
            raise ValueError(f"predictor.alpha_range must satisfy 0 <= lo <= hi <= 1, got {list(alpha_range)}")
        if not (0.0 <= b0 <= b1 <= 1.0):
            raise ValueError(f"predictor.beta_range must satisfy 0 <= lo <= hi <= 1, got {list(beta_range)}")
        if context_gain_max is not None and not (math.isfinite(context_gain_max) and context_gain_max > 0):
            raise ValueError(f"predictor.context_gain_max must be positive or null, got {context_gain_max!r}")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        H = int(hidden)
        n_in = 2 + FEATURES[features]
        self.scaling = scaling
        self.hidden, self.act_name, self.target, self.features_kind = H, activation, target, features
        self.name = name
        self.context_gain_max = context_gain_max
        self.act = get_activation(activation)
        self.VH = uniform_((H, n_in), gen, init_scale, dtype)
        self.VC = uniform_((H, H), gen, init_scale, dtype)
        self.Vb = uniform_((H,), gen, init_scale, dtype)
        self.W = uniform_((3, H), gen, init_scale, dtype)
        self.Wb = uniform_((3,), gen, init_scale, dtype)
        alpha = a0 + (a1 - a0) * torch.rand(H, generator=gen, dtype=dtype)
        beta = b0 + (b1 - b0) * torch.rand(H, generator=gen, dtype=dtype)
        if context_gain_max is not None:
            beta = torch.minimum(beta, context_gain_max * (1.0 - alpha))
        self.register_buffer("alpha", alpha)
        self.register_buffer("beta", beta)
        register_scaling(self, scaling, dtype)

    @property
    def n_inputs(self) -> int:
        return self.VH.shape[-1]

    def context_gain(self) -> torch.Tensor:
        return self.beta / (1.0 - self.alpha)

    def initial_state(self, batch_shape):
        z = self.VC.new_zeros(tuple(batch_shape) + (self.hidden,))
        return (z, z)

    def inputs(self, u: torch.Tensor, q_in: torch.Tensor) -> torch.Tensor:
        un = (u - self.u_centre) / self.u_scale
        return torch.cat((un, pose_features(q_in, self.q_centre, self.q_scale, self.features_kind)), dim=-1)

    def decode(self, O: torch.Tensor, q_in: torch.Tensor) -> torch.Tensor:
        if self.target == "increment":
            return q_in + self.d_scale * O
        return self.q_centre + self.q_scale * O

    def step(self, u, q_in, state: State):
        hco_prev, h_prev = state
        hco = self.alpha * hco_prev + self.beta * h_prev
        net = mm1(self.inputs(u, q_in), self.VH.mT) + mm1(hco, self.VC.mT) - self.Vb
        h = self.act(net)
        O = mm1(h, self.W.mT) - self.Wb
        return self.decode(O, q_in), (hco, h)

    def metadata(self):
        return {"kind": "elman", "name": self.name, "hidden": self.hidden, "n_inputs": self.n_inputs,
                "activation": self.act_name, "target": self.target, "features": self.features_kind,
                "scaling": self.scaling.as_dict()}


    def fast_sgd_epoch(self, u: torch.Tensor, q: torch.Tensor, lr: float, parallel: bool):
        """The per-pattern SGD epoch without autograd (see :func:`_sgd_epoch`), or None when
        this network is not the one it is written for. Returns (MSE, finite)."""
        if not (self.act_name == "bipolar" and self.features_kind == "pose" and self.target == "increment"
                and all(p.requires_grad for p in (self.VH, self.VC, self.Vb, self.W, self.Wb))):
            return None
        from ..ckernels import elman_sgd_epoch

        args = (u, q, self.VH, self.VC, self.Vb, self.W, self.Wb, self.alpha, self.beta, self.u_centre,
                self.u_scale, self.q_centre, self.q_scale, self.d_scale)
        out = elman_sgd_epoch(*args, float(lr), bool(parallel))  # compiled, when available
        if out is None:
            with torch.no_grad():
                out = _sgd_epoch(*args, float(lr), bool(parallel))
        sq, finite = out
        return float(sq) / (u.shape[0] * u.shape[1]), bool(finite)

    def _scripted_free_run(self) -> bool:
        return self.act_name == "bipolar" and self.features_kind == "pose" and self.target == "increment"

    def loss_inputs(self, u, q_in, state: State, q_target):
        """What :meth:`loss_and_grad_from` needs that does not depend on the weights (fixed
        for a whole L-BFGS step), or None when this network is not the bipolar one the
        written-out gradient is for."""
        if self.act_name != "bipolar":
            return None
        hco_prev, h_prev = state
        hco = self.alpha * hco_prev + self.beta * h_prev
        G = self.inputs(u, q_in)
        base, s = (q_in, self.d_scale) if self.target == "increment" else (self.q_centre.expand_as(q_in),
                                                                            self.q_scale)
        return [t.reshape(1, -1, t.shape[-1]) for t in (G, hco, base, q_target)], s

    def loss_and_grad_from(self, inputs):
        """The identification loss (``identification._scaled_loss``, mean over patterns)
        of one step from recorded states, and its gradient, written out (no autograd
        graph: ~40 ops instead of ~110 per evaluation). Returns (loss, [dVH, dVC, dVb, dW, dWb])."""
        flat, s = inputs
        out = _sp_loss_grad(*flat, self.VH[None], self.VC[None], self.Vb[None, None], self.W[None],
                            self.Wb[None, None], self.d_scale, s)
        return out[0].reshape(()), [g.reshape(w.shape) for g, w in zip(out[1:], (self.VH, self.VC, self.Vb,
                                                                                 self.W, self.Wb))]

    def objective_from(self, inputs):
        """:meth:`loss_and_grad_from` as a :class:`~mobile_nn.lbfgs.Objective` of the flat
        parameters [VH, VC, Vb, W, Wb] (for ``BatchedLBFGS.step_objective``)."""
        flat, s = inputs
        return _SPObjective(*flat, self.d_scale, s, [list(p.shape) for p in (self.VH, self.VC, self.Vb, self.W,
                                                                             self.Wb)])

    def loss_and_grad(self, u, q_in, state: State, q_target):
        """:meth:`loss_and_grad_from` of :meth:`loss_inputs` (None if not applicable)."""
        inputs = self.loss_inputs(u, q_in, state, q_target)
        return None if inputs is None else self.loss_and_grad_from(inputs)

    @torch.no_grad()
    def record_states(self, u, q, q0=None, parallel=False):
        # Series-parallel fast path: the inputs are known for all k, so their projection is
        # one matmul and only the context recurrence is left in the Python loop.
        if parallel and self._scripted_free_run():
            preds, ins, hcos, hs = _free_run(u, q0, self.VH.mT[None], self.VC.mT[None], self.Vb, self.W.mT[None],
                                             self.Wb, self.alpha, self.beta, self.u_centre, self.u_scale,
                                             self.q_centre, self.q_scale, self.d_scale)
            return preds, [ins, hcos, hs]
        if parallel or self.act_name != "bipolar":
            return super().record_states(u, q, q0=q0, parallel=parallel)
        T = u.shape[-2]
        q_in = q[..., :T, :]
        pre = 0.5 * (mm1(self.inputs(u, q_in), self.VH.mT) - self.Vb)
        vc_half = (0.5 * self.VC.mT).unsqueeze(0)
        hco_all, h_before, h_all = _context_recurrence(pre, vc_half, self.alpha, self.beta)
        preds = self.decode(mm1(h_all, self.W.mT) - self.Wb, q_in)
        return preds, [q_in, hco_all, h_before]


@script
def _context_recurrence(pre: torch.Tensor, vc_half: torch.Tensor, alpha: torch.Tensor,
                        beta: torch.Tensor):
    """hco(k) = alpha hco(k-1) + beta h(k-1), h(k) = tanh(pre(k) + hco(k) VC^T / 2) over the
    time axis -2 of ``pre``: the context states before each step, the hidden states before
    and after each step (the eager loop's ops, scripted: no interpreter per step, and no
    reshapes: the loop runs on (B, M, H)). ``vc_half`` is (B, H, H): B = 1 for one network,
    B = P for P stacked ones whose ``pre`` has the member dimension in front (see
    :func:`~.base.mm1`); alpha, beta (H,) or per member (B, ..., H)."""
    B, H = vc_half.shape[0], vc_half.shape[-1]
    T = pre.shape[-2]
    lead = pre.shape[:-2]
    if alpha.dim() > 1:
        alpha, beta = alpha.reshape([B, 1, -1]), beta.reshape([B, 1, -1])
    pre3 = pre.reshape([B, -1, T, H])
    hco = torch.zeros([B, pre3.shape[1], H], dtype=pre.dtype)
    h = hco
    hcos: list[torch.Tensor] = []
    hs: list[torch.Tensor] = []
    for k in range(T):
        hcos.append(hco)
        hs.append(h)
        hco = hco * alpha + h * beta
        h = torch.tanh(pre3[:, :, k] + hco @ vc_half)
    hs.append(h)
    shape = lead + [T, H]
    return (torch.stack(hcos, dim=-2).reshape(shape), torch.stack(hs[:-1], dim=-2).reshape(shape),
            torch.stack(hs[1:], dim=-2).reshape(shape))


@script
def _free_run(u: torch.Tensor, q0: torch.Tensor, VHt: torch.Tensor, VCt: torch.Tensor, Vb: torch.Tensor,
              Wt: torch.Tensor, Wb: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor, u_c: torch.Tensor,
              u_s: torch.Tensor, q_c: torch.Tensor, q_s: torch.Tensor, d_scale: torch.Tensor):
    """The parallel (free-run) recording of the bipolar / pose-features / increment network:
    ``Predictor.record_states(parallel=True)`` with the eager ``step``'s arithmetic, scripted.
    Weights (B, ., .) as in :func:`_context_recurrence`; per-member vectors (B, ..., H) or
    shared (H,). The loop runs on (B, M, .) tensors (M: the other leading dims), so each
    product is the eager bmm without reshapes around it, and the wheel-speed scaling,
    elementwise, is done for all steps at once: the same numbers, ~17 ops a step instead of
    ~26. Returns the predictions and, per step, the pose input and the two states before it."""
    B, H = VHt.shape[0], VCt.shape[-1]
    T = u.shape[-2]
    lead = q0.shape[:-1]
    if Vb.dim() > 1:
        Vb, Wb = Vb.reshape([B, 1, -1]), Wb.reshape([B, 1, -1])
    if alpha.dim() > 1:
        alpha, beta = alpha.reshape([B, 1, -1]), beta.reshape([B, 1, -1])
    un = ((u - u_c) / u_s).reshape([B, -1, T, u.shape[-1]])
    q_in = q0.reshape([B, -1, q0.shape[-1]])
    hco = torch.zeros([B, q_in.shape[1], H], dtype=q0.dtype)
    h = hco
    preds: list[torch.Tensor] = []
    ins: list[torch.Tensor] = []
    hcos: list[torch.Tensor] = []
    hs: list[torch.Tensor] = []
    for k in range(T):
        ins.append(q_in)
        hcos.append(hco)
        hs.append(h)
        hco = alpha * hco + beta * h
        x = torch.cat((un[:, :, k], (q_in - q_c) / q_s), -1)
        h = torch.tanh(0.5 * (x @ VHt + hco @ VCt - Vb))
        q_in = q_in + d_scale * (h @ Wt - Wb)
        preds.append(q_in)
    res: list[torch.Tensor] = []
    for xs in (preds, ins, hcos, hs):
        res.append(torch.stack(xs, -2).reshape(lead + [T, xs[0].shape[-1]]))
    return res[0], res[1], res[2], res[3]


def _sp_loss_grad_fn(G: torch.Tensor, hco: torch.Tensor, base: torch.Tensor, q_t: torch.Tensor,
                  VH: torch.Tensor, VC: torch.Tensor, Vb: torch.Tensor, W: torch.Tensor, Wb: torch.Tensor,
                  d_scale: torch.Tensor, out_scale: torch.Tensor):
    """Loss and gradient of :meth:`ModifiedElman.loss_and_grad` for B networks at once:
    inputs (B, M, .), weights (B, ., .) with the biases (B, 1, .). Every product is a
    batched matmul (bias sums too, against a row of ones), so network b's numbers do
    not depend on B (see ``models.base.mm1``)."""
    net = G @ VH.mT + hco @ VC.mT - Vb
    h = torch.tanh(0.5 * net)
    O = h @ W.mT - Wb
    dq = q_t - (base + out_scale * O)
    th = dq[..., 2:]
    two_pi = 2.0 * math.pi
    e = torch.cat((dq[..., :2], th - two_pi * torch.round(th / two_pi)), -1) / d_scale
    M = G.shape[1]
    loss = (0.5 * (e * e).sum(-1)).mean(-1)
    # d loss / d O = -e (out_scale / d_scale) / M; then back through W and the bipolar layer
    gO = e * (out_scale / d_scale) * (-1.0 / M)
    ones = torch.ones((G.shape[0], 1, M), dtype=G.dtype)
    gnet = (gO @ W) * (0.5 * (1.0 - h * h))
    return loss, gnet.mT @ G, gnet.mT @ hco, -(ones @ gnet), gO.mT @ h, -(ones @ gO)


# plain above so that TorchScript code (_SPObjective) can call it: a wrapped function's
# globals would be models.base's
_sp_loss_grad = script(_sp_loss_grad_fn)


@script_class
class _SPObjective:
    """The series-parallel loss of fixed recorded inputs as a function of the flat
    parameters X (1, n) = [VH, VC, Vb, W, Wb]: :func:`_sp_loss_grad` on X's pieces (fresh
    tensors, as the parameters are) and the gradient concatenated in the same order, which
    is what the L-BFGS closure over :meth:`ModifiedElman.loss_and_grad_from` computes."""

    def __init__(self, G: torch.Tensor, hco: torch.Tensor, base: torch.Tensor, q_t: torch.Tensor,
                 d_scale: torch.Tensor, out_scale: torch.Tensor, shapes: List[List[int]]):
        self.G, self.hco, self.base, self.q_t = G, hco, base, q_t
        self.d_scale, self.out_scale = d_scale, out_scale
        self.shapes = shapes

    def evaluate(self, X: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        ws: List[torch.Tensor] = []
        o = 0
        for shp in self.shapes:
            k = 1
            for v in shp:
                k *= v
            ws.append(X[0, o:o + k].reshape(shp).clone())
            o += k
        out = _sp_loss_grad_fn(self.G, self.hco, self.base, self.q_t, ws[0][None], ws[1][None], ws[2][None, None],
                            ws[3][None], ws[4][None, None], self.d_scale, self.out_scale)
        return out[0].reshape(1), torch.cat([g.reshape(1, -1) for g in out[1:]], 1)


@script
def _sgd_epoch(u: torch.Tensor, q: torch.Tensor, VH: torch.Tensor, VC: torch.Tensor, Vb: torch.Tensor,
               W: torch.Tensor, Wb: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor,
               u_c: torch.Tensor, u_s: torch.Tensor, q_c: torch.Tensor, q_s: torch.Tensor,
               d_scale: torch.Tensor, lr: float, parallel: bool):
    """One epoch of the paper's per-pattern rule for the bipolar / pose-features /
    increment-target network, gradients written out (eq. 15-26 in network units: the loss
    of ``identification._scaled_loss``), the weights updated in place after every pattern
    as ``SGD`` would. Returns (summed pose squared error, all losses finite)."""
    S, T = u.shape[0], u.shape[1]
    H = VC.shape[0]
    sq = torch.zeros((), dtype=u.dtype)
    finite = True
    un_all = (u - u_c) / u_s
    for s in range(S):
        hco = torch.zeros(H, dtype=u.dtype)
        h = torch.zeros(H, dtype=u.dtype)
        q_in = q[s, 0]
        for k in range(T):
            if not parallel:
                q_in = q[s, k]
            hco = alpha * hco + beta * h
            G = torch.cat((un_all[s, k], (q_in - q_c) / q_s))
            h = torch.tanh(0.5 * (VH @ G + VC @ hco - Vb))
            O = W @ h - Wb
            q_hat = q_in + d_scale * O
            dq = q[s, k + 1] - q_hat
            dth = torch.atan2(torch.sin(dq[2:]), torch.cos(dq[2:]))
            e = torch.cat((dq[:2], dth)) / d_scale
            # d loss / d O = -e (increment target: dq_hat/dO = d_scale cancels the 1/d_scale)
            gO = -e
            dnet = (W.t() @ gO) * (0.5 * (1.0 - h * h))
            W.sub_(lr * torch.outer(gO, h))
            Wb.add_(gO, alpha=lr)
            VH.sub_(lr * torch.outer(dnet, G))
            VC.sub_(lr * torch.outer(dnet, hco))
            Vb.add_(dnet, alpha=lr)
            sq = sq + (dq[0] * dq[0] + dq[1] * dq[1] + dth[0] * dth[0])
            q_in = q_hat
        finite = finite and bool(torch.isfinite(VH).all()) and bool(torch.isfinite(W).all())
    return sq, finite
