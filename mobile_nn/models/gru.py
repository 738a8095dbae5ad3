"""A GRU predictor: the ablation of the modified Elman context by a gated recurrent unit."""
from __future__ import annotations

import torch
from torch import nn

from ..scaling import Scaling
from .base import Predictor, check_predictor_args, register_scaling
from .elman import FEATURES, pose_features

__all__ = ["GRUPredictor"]


class GRUPredictor(Predictor):
    """q_m(k+1) = q_in + d_scale * (W h(k) + b), h(k) = GRUCell(G(k), h(k-1)), G as for the
    Elman predictor ([VR, VL] scaled plus pose features); increments as output.

    Args:
        scaling: unit conversions. hidden: GRU units. features: ``pose`` or ``trig``.
        init_scale: weights start ~ U(-init_scale, init_scale). generator: RNG."""

    def __init__(self, scaling: Scaling, hidden: int = 6, features: str = "pose", init_scale: float = 0.5,
                 generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64, name: str = "gru"):
        super().__init__()
        check_predictor_args(hidden, features, FEATURES)
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        self.scaling, self.hidden, self.features_kind, self.name = scaling, int(hidden), features, name
        self.cell = nn.GRUCell(2 + FEATURES[features], self.hidden, dtype=dtype)
        self.out = nn.Linear(self.hidden, 3, dtype=dtype)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_((2 * torch.rand(p.shape, generator=gen, dtype=dtype) - 1) * init_scale)
        register_scaling(self, scaling, dtype)

    def initial_state(self, batch_shape):
        return (self.out.weight.new_zeros(tuple(batch_shape) + (self.hidden,)),)

    def step(self, u, q_in, state):
        (h,) = state
        un = (u - self.u_centre) / self.u_scale
        g = torch.cat((un, pose_features(q_in, self.q_centre, self.q_scale, self.features_kind)), dim=-1)
        shape = torch.broadcast_shapes(g.shape[:-1], h.shape[:-1])
        g2 = g.expand(shape + g.shape[-1:]).reshape(-1, g.shape[-1])
        h2 = self.cell(g2, h.expand(shape + h.shape[-1:]).reshape(-1, self.hidden)).reshape(shape + (self.hidden,))
        return q_in + self.d_scale * self.out(h2), (h2,)

    def metadata(self):
        return {"kind": "gru", "name": self.name, "hidden": self.hidden, "features": self.features_kind,
                "scaling": self.scaling.as_dict()}
