"""An MLP (NARX) predictor: no recurrent state, the last inputs and poses as regressors."""
from __future__ import annotations

import torch

from ..layout import cat_features, linear
from ..scaling import Scaling
from .base import Predictor, check_predictor_args, get_activation, register_scaling, uniform_
from .elman import FEATURES, pose_features

__all__ = ["NARXPredictor"]


class NARXPredictor(Predictor):
    """q_m(k+1) = q_in + d_scale * MLP([u(k), u(k-1), pose features(q_in(k)),
    (q_in(k) - q_in(k-1)) / d_scale]); the 'state' is only the previous input and pose.

    Args:
        scaling: unit conversions. hidden: hidden units. features: ``pose`` or ``trig``.
        activation: hidden activation. init_scale, generator: initial weights."""

    def __init__(self, scaling: Scaling, hidden: int = 6, features: str = "pose", activation: str = "bipolar",
                 init_scale: float = 0.5, generator: torch.Generator | None = None,
                 dtype: torch.dtype = torch.float64, name: str = "narx"):
        super().__init__()
        check_predictor_args(hidden, features, FEATURES)
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        self.scaling, self.hidden, self.features_kind, self.name = scaling, int(hidden), features, name
        self.act_name, self.act = activation, get_activation(activation)
        n_in = 4 + FEATURES[features] + 3
        self.V = uniform_((self.hidden, n_in), gen, init_scale, dtype)
        self.Vb = uniform_((self.hidden,), gen, init_scale, dtype)
        self.W = uniform_((3, self.hidden), gen, init_scale, dtype)
        self.Wb = uniform_((3,), gen, init_scale, dtype)
        register_scaling(self, scaling, dtype)

    def initial_state(self, batch_shape):
        # before k = 0 the robot was at rest (u = 0) where it is now (marked by NaN-free zeros
        # and a flag: the first pose difference is taken as zero)
        z2 = self.W.new_zeros(tuple(batch_shape) + (2,))
        z3 = self.W.new_full(tuple(batch_shape) + (3,), float("nan"))
        return (z2, z3)

    def step(self, u, q_in, state):
        u_prev, q_prev = state
        dq = torch.nan_to_num(q_in - q_prev, nan=0.0) / self.d_scale
        un = (u - self.u_centre) / self.u_scale
        upn = (u_prev - self.u_centre) / self.u_scale
        feats = pose_features(q_in, self.q_centre, self.q_scale, self.features_kind)
        shape = torch.broadcast_shapes(un.shape[:-1], upn.shape[:-1], feats.shape[:-1], dq.shape[:-1])
        g = cat_features([x.expand(shape + x.shape[-1:]) for x in (un, upn, feats, dq)])
        h = self.act(linear(g, self.V) - self.Vb)
        return q_in + self.d_scale * (linear(h, self.W) - self.Wb), (u.expand(shape + (2,)), q_in.expand(shape + (3,)))

    def metadata(self):
        return {"kind": "narx", "name": self.name, "hidden": self.hidden, "features": self.features_kind,
                "activation": self.act_name, "scaling": self.scaling.as_dict()}
