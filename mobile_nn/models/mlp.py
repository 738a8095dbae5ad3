"""The feedforward kinematics neural controller of eq. 27-31 (figure 4): an MLP 8-11-2."""
from __future__ import annotations

import torch

from ..checks import number
from ..layout import cat_features, linear
from ..robot import body_to_wheels, wrap_angle
from ..scaling import Scaling
from .base import Controller, get_activation, register_scaling, uniform_
from .elman import pose_features

__all__ = ["MLPController", "INPUTS", "error_features", "soft_bound"]

PINNED = ("V", "Vb", "W", "Wb")

#: The 8 inputs each choice feeds the controller.
INPUTS = {
    # Invariant to where the robot is and which way it faces, so one controller can serve
    # any trajectory: the body-frame error to the next reference pose, the body-frame
    # reference increment after it (the feedforward), and the previous control.
    "error": ("ex(k+1)", "ey(k+1)", "etheta(k+1)", "dxr(k+2)", "dyr(k+2)", "dthetar(k+2)",
              "VR(k-1)", "VL(k-1)"),
    # Absolute quantities: the next reference pose, the current pose, the previous control.
    "paper": ("xr(k+1)", "yr(k+1)", "thetar(k+1)", "x(k)", "y(k)", "theta(k)", "VR(k-1)", "VL(k-1)"),
}


def soft_bound(u: torch.Tensor, v_max: float, knee: float) -> torch.Tensor:
    """``u`` unchanged up to ``knee * v_max`` in magnitude, then a tanh tail to ``v_max``, with slope 1 at the knee.
    A plain ``v_max tanh(u / v_max)`` (``knee=0``) shrinks every command, so a robot on a feasible reference lags
    it, and reaching near ``v_max`` takes outputs where the gradient has gone (0.99 ``v_max`` at 2.65 ``v_max``);
    this one passes the feasible part as it is, and at knee 0.9 gives 0.99 ``v_max`` at 1.05 ``v_max``."""
    k, a = knee * v_max, u.abs()
    return torch.where(a <= k, u, torch.sign(u) * (k + (v_max - k) * torch.tanh((a - k) / (v_max - k))))


def error_features(q: torch.Tensor, q_ref1: torch.Tensor, dref: torch.Tensor, un: torch.Tensor,
                   d_scale2: torch.Tensor) -> torch.Tensor:
    """The ``error`` inputs: the body-frame error to q_r(k+1) and the body-frame reference
    increment ``dref`` = q_r(k+2) - q_r(k+1), scaled, then the scaled previous control
    ``un``; one cos/sin of the heading serves both rotations."""
    th = q[..., 2:3]
    c, s = torch.cos(th), torch.sin(th)
    d1 = q_ref1 - q
    d2 = dref.expand_as(d1)
    d = cat_features((d1, d2))
    x, y = d[..., 0::3], d[..., 1::3]
    ex, ey = c * x + s * y, c * y - s * x  # both rotations at once
    e = cat_features((ex[..., :1], ey[..., :1], wrap_angle(d1[..., 2:]), ex[..., 1:], ey[..., 1:], d2[..., 2:]))
    return cat_features((e / d_scale2, un))


class MLPController(Controller):
    """netc = Vcont z - Vbc (bias input -1), hc = H(netc) bipolar, uff = Wcont hc - Wbc linear.

    The outputs uff1, uff2 are the wheel speeds VR, VL in scaled units; ``forward``
    returns them in m/s (with ``feedforward``, a correction to the reference's own).

    Args:
        scaling: unit conversions shared with the predictor.
        hidden: hidden units (paper: 11).
        inputs: which 8 inputs, a key of :data:`INPUTS`.
        activation: hidden activation (paper: bipolar sigmoid, eq. 29).
        init_scale: weights start ~ U(-init_scale, init_scale).
        generator: RNG for the initial weights.
        v_max: actuator bound (m/s): each wheel speed passes through :func:`soft_bound`, so it holds by
            construction and training runs through it; None: unbounded.
        bound_knee: the fraction of ``v_max`` below which commands pass unchanged, in [0, 1); 0 is
            v_max tanh(. / v_max), which checkpoints saved before this option rebuild with.
        feedforward: ``error`` inputs only: the output is the reference chord's own wheel speeds plus a feedback
            correction that vanishes on the reference (see :meth:`forward`), so a controller trained on the
            lemniscate tracks other curves; False: the paper's MLP, which learns that feedforward too.
        L, Ts: the robot's wheel base (m) and sample time (s), for ``feedforward``."""

    def __init__(self, scaling: Scaling, hidden: int = 11, inputs: str = "error",
                 activation: str = "bipolar", init_scale: float = 0.5,
                 generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64,
                 name: str = "mlp", v_max: float | None = None, feedforward: bool = False,
                 L: float | None = None, Ts: float | None = None, bound_knee: float = 0.9):
        super().__init__()
        self.v_max = number("controller.model.v_max", v_max, 0, strict=True, none=True)
        self.bound_knee = number("controller.model.bound_knee", bound_knee, 0)
        if self.bound_knee >= 1:
            raise ValueError(f"controller.model.bound_knee must be below 1, got {bound_knee!r}")
        if not isinstance(feedforward, bool):
            raise ValueError(f"controller.model.feedforward must be true or false, got {feedforward!r}")
        if feedforward and inputs != "error":
            raise ValueError("controller.model.feedforward needs controller.model.inputs=error (the reference chord)")
        self.feedforward = feedforward
        self.L, self.Ts = (number(f"controller.model.{k}", v, 0, strict=True, none=not feedforward)
                           for k, v in (("L", L), ("Ts", Ts)))
        if int(hidden) < 1:
            raise ValueError(f"controller.model.hidden must be >= 1, got {hidden!r}")
        if inputs not in INPUTS:
            raise ValueError(f"controller.model.inputs must be one of {list(INPUTS)}, got {inputs!r}")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        H = int(hidden)
        self.n_inputs = len(INPUTS[inputs])
        self.scaling, self.hidden, self.inputs_kind, self.act_name, self.name = scaling, H, inputs, activation, name
        self.act = get_activation(activation)
        self.V = uniform_((H, self.n_inputs), gen, init_scale, dtype)
        self.Vb = uniform_((H,), gen, init_scale, dtype)
        self.W = uniform_((2, H), gen, init_scale, dtype)
        self.Wb = uniform_((2,), gen, init_scale, dtype)
        register_scaling(self, scaling, dtype, "u_centre", "u_scale", "d_scale")
        self.register_buffer("d_scale2", torch.tensor(list(scaling.d_scale) * 2, dtype=dtype))
        register_scaling(self, scaling, dtype, "q_centre", "q_scale")

    def features(self, q, q_ref1, q_ref2, u_prev):
        un = (u_prev - self.u_centre) / self.u_scale
        if self.inputs_kind == "paper":
            qc, qs = self.q_centre, self.q_scale
            return cat_features((pose_features(q_ref1, qc, qs, "pose").expand_as(q), pose_features(q, qc, qs, "pose"),
                                 un))
        return error_features(q, q_ref1, q_ref2 - q_ref1, un, self.d_scale2)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if not self.feedforward:
            u = self.u_centre + self.u_scale * self._net(z)
        else:
            # The wheel speeds that drive the next reference chord (q_r(k+1) -> q_r(k+2): v, omega from its length
            # and turn), plus the network at z minus the network where a robot on the reference would be (its error
            # to q_r(k+1) that chord, straight ahead): one on a circle of any size stays on it; on other curves the
            # chords change slowly, and the network sees only the feedback.
            ds = self.d_scale
            dx, dy = z[..., 3:4] * ds[0], z[..., 4:5] * ds[1]
            # sqrt, not hypot: ONNX has no hypot, and the tiny term keeps the gradient finite at rest
            chord = torch.sqrt(dx * dx + dy * dy + torch.finfo(z.dtype).tiny)
            on = cat_features((chord / ds[0], torch.zeros_like(chord), z[..., 5:6], z[..., 3:]))
            pinned = tuple(getattr(self, "pinned_" + k) for k in PINNED) if hasattr(self, "pinned_V") else ()
            correction = self._net(z) - self._net(on, pinned)
            u_chord = body_to_wheels(cat_features((chord, z[..., 5:6] * ds[2])) / self.Ts, self.L)
            u = u_chord + self.u_scale * correction
        return u if self.v_max is None else soft_bound(u, self.v_max, self.bound_knee)

    def _net(self, z: torch.Tensor, weights: tuple = ()) -> torch.Tensor:
        V, Vb, W, Wb = weights or (self.V, self.Vb, self.W, self.Wb)
        return linear(self.act(linear(z, V) - Vb), W) - Wb

    def begin_adapting(self) -> None:
        """With ``feedforward``, the network where a robot on the reference would be stays at the weights adaptation
        starts from, so adaptation can move the command on the reference too: the offset a mismatched plant needs,
        which a correction that vanishes there cannot hold. (Until then, and in training, both are the current ones.)"""
        for k in PINNED:  # buffers, so that .to() and copies take them along; not saved
            self.register_buffer("pinned_" + k, getattr(self, k).detach().clone(), persistent=False)

    def metadata(self):
        return {"kind": "mlp", "name": self.name, "hidden": self.hidden, "n_inputs": self.n_inputs,
                "inputs": self.inputs_kind, "activation": self.act_name, "v_max": self.v_max,
                "bound_knee": self.bound_knee, "feedforward": self.feedforward, "L": self.L, "Ts": self.Ts,
                "scaling": self.scaling.as_dict()}
