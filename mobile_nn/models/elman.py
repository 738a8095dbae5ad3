"""The modified Elman network of eq. 10-13 (figure 3): the position and orientation predictor."""
from __future__ import annotations

import math
from typing import Sequence

import torch

from ..layout import cat_features, linear, zeros
from ..scaling import Scaling
from .base import Predictor, State, check_predictor_args, get_activation, register_scaling, uniform_

__all__ = ["ModifiedElman", "pose_features"]

FEATURES = {"pose": 3, "trig": 4}


def pose_features(q: torch.Tensor, qc: torch.Tensor, qs: torch.Tensor, kind: str) -> torch.Tensor:
    """Scaled pose inputs (centre ``qc``, scale ``qs``): ``pose`` = (x, y, theta) as in the
    paper; ``trig`` = (x, y, cos theta, sin theta), which is periodic in the heading and so
    does not extrapolate when theta winds up (circles, long runs)."""
    if kind == "pose":
        return (q - qc) / qs
    xy = (q[..., :2] - qc[:2]) / qs[:2]
    return cat_features((xy, torch.cos(q[..., 2:3]), torch.sin(q[..., 2:3])))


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
        generator: the RNG for weights and alpha/beta."""

    def __init__(self, scaling: Scaling, hidden: int = 6, activation: str = "bipolar",
                 target: str = "increment", features: str = "pose",
                 alpha_range: Sequence[float] = (0.0, 1.0), beta_range: Sequence[float] = (0.0, 1.0),
                 context_gain_max: float | None = 2.0, init_scale: float = 0.5,
                 generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64, name: str = "elman"):
        super().__init__()
        check_predictor_args(hidden, features, FEATURES)
        if target not in ("increment", "absolute"):
            raise ValueError(f"predictor.target must be 'increment' or 'absolute', got {target!r}")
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
        self.scaling, self.name, self.context_gain_max = scaling, name, context_gain_max
        self.hidden, self.act_name, self.target, self.features_kind = H, activation, target, features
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
        z = zeros(self.VC, batch_shape, self.hidden)
        return (z, z)

    def inputs(self, u: torch.Tensor, q_in: torch.Tensor) -> torch.Tensor:
        un = (u - self.u_centre) / self.u_scale
        return cat_features((un, pose_features(q_in, self.q_centre, self.q_scale, self.features_kind)))

    def decode(self, O: torch.Tensor, q_in: torch.Tensor) -> torch.Tensor:
        if self.target == "increment":
            return q_in + self.d_scale * O
        return self.q_centre + self.q_scale * O

    def input_drive(self, u, q_in):
        return linear(self.inputs(u, q_in), self.VH)

    def step(self, u, q_in, state: State, input_drive=None):
        hco_prev, h_prev = state
        hco = self.alpha * hco_prev + self.beta * h_prev
        net = (self.input_drive(u, q_in) if input_drive is None else input_drive) + linear(hco, self.VC) - self.Vb
        h = self.act(net)
        O = linear(h, self.W) - self.Wb
        return self.decode(O, q_in), (hco, h)

    def metadata(self):
        return {"kind": "elman", "name": self.name, "hidden": self.hidden, "n_inputs": self.n_inputs,
                "activation": self.act_name, "target": self.target, "features": self.features_kind,
                "scaling": self.scaling.as_dict()}
