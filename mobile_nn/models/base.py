"""Small abstract bases for the two kinds of network: a pose predictor and a controller."""
from __future__ import annotations

import abc
from typing import Any

import torch
from torch import nn

from ..scaling import Scaling

State = tuple[torch.Tensor, ...]


def bipolar(x: torch.Tensor) -> torch.Tensor:
    """Eq. 29: 2 / (1 + exp(-x)) - 1, computed as tanh(x / 2) (same function, no overflow)."""
    return torch.tanh(0.5 * x)


ACTIVATIONS = {"bipolar": bipolar, "logistic": torch.sigmoid, "tanh": torch.tanh}


def get_activation(name: str):
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; known: {', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def uniform_(shape, gen: torch.Generator, scale: float, dtype) -> nn.Parameter:
    return nn.Parameter((2.0 * torch.rand(shape, generator=gen, dtype=dtype) - 1.0) * scale)


def register_scaling(module: nn.Module, scaling: Scaling, dtype, *names: str) -> None:
    """Store the scaling constants as buffers (saved with the weights, moved with .to())."""
    values = {"u_centre": scaling.u_centre, "u_scale": scaling.u_scale, "d_scale": list(scaling.d_scale),
              "q_centre": list(scaling.q_centre), "q_scale": list(scaling.q_scale)}
    for k in names or values:
        module.register_buffer(k, torch.tensor(values[k], dtype=dtype))


def check_predictor_args(hidden, features: str, allowed) -> None:
    if int(hidden) < 1:
        raise ValueError(f"predictor.hidden must be >= 1, got {hidden!r}")
    if features not in allowed:
        raise ValueError(f"predictor.features must be one of {list(allowed)}, got {features!r}")


class Predictor(nn.Module, abc.ABC):
    """A one-step model q_m(k+1) = P(u(k), q_in(k), state(k)) of the robot.

    ``q_in`` is the measured pose in the series-parallel configuration and the model's own
    previous output in the parallel one. All tensors broadcast over leading dimensions, so
    calling :meth:`step` with a time axis and the states recorded before each step
    evaluates a whole sequence in one go (the truncated gradient the paper's eq. 15-26
    use, which treats the recurrent state as an input)."""

    scaling: Scaling

    @abc.abstractmethod
    def initial_state(self, batch_shape: tuple[int, ...]) -> State:
        """The state before the first step (zeros for the recurrent models)."""

    @abc.abstractmethod
    def step(self, u: torch.Tensor, q_in: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        """One prediction: wheel speeds (..., 2), pose (..., 3), state[, input_drive] -> (q_m(k+1), state)."""

    def metadata(self) -> dict[str, Any]:
        """Plain-type description saved beside the weights (and checked on load)."""
        return {}

    def input_drive(self, u: torch.Tensor, q_in: torch.Tensor) -> torch.Tensor | None:
        """The part of :meth:`step` that needs no state, for many steps at once; a step is given its slice as
        ``input_drive`` (None, the default: there is no such part, and :meth:`step` is given nothing)."""
        return None

    def record_states(self, u: torch.Tensor, q: torch.Tensor | None, q0: torch.Tensor | None = None,
                      parallel: bool = False) -> tuple[torch.Tensor, list[State]]:
        """Run over a sequence (with autograd or without: the caller's context decides).

        Args:
            u: (..., T, 2) wheel speeds.
            q: (..., T+1, 3) measured poses (series-parallel input), or None in parallel mode.
            q0: (..., 3) start pose for the parallel mode.
            parallel: feed the model's own output back as the pose input.
        Returns:
            predictions (..., T, 3), and the per-step (pose input, state-before-step) stacked
            over time as ``[q_in (..., T, 3), *state tensors (..., T, ...)]``."""
        T = u.shape[-2]
        drive = None if parallel else self.input_drive(u, q[..., :T, :])  # teacher-forced: fewer ops a step
        state = self.initial_state(u.shape[:-2])
        q_in = q0 if parallel else q[..., 0, :]
        preds, ins, states = [], [], []
        for k in range(T):
            if not parallel:
                q_in = q[..., k, :]
            ins.append(q_in)
            states.append(state)
            extra = () if drive is None else (drive[..., k, :],)
            q_in, state = self.step(u[..., k, :], q_in, state, *extra)
            preds.append(q_in)
        return torch.stack(preds, dim=-2), [torch.stack(ins, dim=-2)] + [torch.stack(s, dim=-2) for s in zip(*states)]


class Controller(nn.Module, abc.ABC):
    """A feedforward controller: features z(k) (..., n_inputs) -> wheel speeds (..., 2)."""

    n_inputs: int

    @abc.abstractmethod
    def features(self, q: torch.Tensor, q_ref1: torch.Tensor, q_ref2: torch.Tensor,
                 u_prev: torch.Tensor) -> torch.Tensor:
        """Inputs from the pose q(k), references q_r(k+1), q_r(k+2) and the previous control."""

    def metadata(self) -> dict[str, Any]:
        return {}

    def begin_adapting(self) -> None:
        """Called when online adaptation starts from the current weights (nothing by default)."""
