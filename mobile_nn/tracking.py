"""One small interface for every tracking controller (neural or classical): reset at the
start of a run, then asked once per sample for the wheel speeds given the measured pose,
it may learn from what it observes afterwards (online adaptation). Evaluation, comparison
and the Gymnasium environment only ever talk to this interface."""
from __future__ import annotations

import abc
import collections
import time

import torch

from .control import FRAMES, NeuralPolicy, model_loss
from .checks import is_int, number
from .robot import wrap_angle
from .trajectories import Reference

__all__ = ["TrackingController", "NeuralTracker"]


class TrackingController(abc.ABC):
    """Base class of every controller that drives the robot along a reference: poses are
    (..., 3) tensors (a batch of robots is a leading shape), commands (..., 2) wheel speeds
    in m/s."""

    name: str = "controller"
    #: seconds spent inside :meth:`act` (and :meth:`observe`) since the last reset
    compute_time_s: float = 0.0
    #: solver failures since the last reset (for optimisation-based controllers)
    failures: int = 0

    def reset(self, q0: torch.Tensor, ref: Reference) -> None:
        """Start a new run from pose ``q0`` along ``ref``."""
        self.compute_time_s, self.failures = 0.0, 0

    @abc.abstractmethod
    def act(self, k: int, q: torch.Tensor, ref: Reference) -> torch.Tensor:
        """Wheel speeds (..., 2) for sample k given the measured pose ``q`` (..., 3)."""

    def observe(self, k: int, q: torch.Tensor, u: torch.Tensor, q_next: torch.Tensor, ref: Reference) -> None:
        """Called after the plant moved: measured pose before/after and the command.
        Learning controllers adapt here; the default does nothing."""

    def timed_act(self, k, q, ref):
        t = time.perf_counter()
        u = self.act(k, q, ref)
        self.compute_time_s += time.perf_counter() - t
        return u


class NeuralTracker(TrackingController):
    """The MLP controller of the paper behind the common interface.

    Args:
        controller: a trained :class:`~mobile_nn.models.base.Controller`.
        predictor: the frozen predictor (needed only when adapting online).
        adapt: keep training the controller online through the frozen predictor while
            it drives (one gradient step per sample, the paper's online rule).
        adapt_lr: learning rate of that online rule.
        adapt_optimizer: ``sgd`` (the paper) or ``adam``.
        adapt_error: ``measured``: the error the robot made, q_r(k+1) minus the measured
            q(k+1), sent back through the predictor's Jacobian d q_m / d u (so errors it does
            not model, a mismatch or a disturbance, are still corrected); ``model``: eq. 32
            as in training, q_r(k+1) - q_m(k+1), which a frozen nominal model cannot see past.
        adapt_delay: samples d before a command first moves the robot (0 for the kinematic
            plant; 1 behind a velocity loop, whose wheel speeds lag the command): the
            error measured at k+1 is credited to the command of step k - d."""

    def __init__(self, controller, predictor=None, adapt: bool = False, adapt_lr: float = 0.01,
                 adapt_optimizer: str = "sgd", frame: str = "exact", name: str | None = None,
                 adapt_error: str = "measured", adapt_delay: int = 0):
        for key, v, known in (("adapt_optimizer", adapt_optimizer, ("sgd", "adam")), ("frame", frame, FRAMES),
                              ("adapt_error", adapt_error, ("measured", "model"))):
            if v not in known:
                raise ValueError(f"controller.{key} must be one of {known}, got {v!r}")
        if not is_int(adapt_delay, 0):
            raise ValueError(f"controller.adapt_delay must be an integer >= 0, got {adapt_delay!r}")
        if adapt and predictor is None:
            raise ValueError("controller.adapt=true needs the predictor")
        self.controller, self.predictor, self.adapt, self.adapt_error = controller, predictor, bool(adapt), adapt_error
        self.adapt_lr = number("controller.adapt_lr", adapt_lr, 0, strict=True)
        self.adapt_optimizer, self.frame, self.adapt_delay = adapt_optimizer, frame, int(adapt_delay)
        self.name = name or ("neural_adaptive" if adapt else "neural")
        self._initial = {k: v.clone() for k, v in controller.state_dict().items()}
        if predictor is not None:
            predictor.requires_grad_(False)

    def reset(self, q0, ref):
        super().reset(q0, ref)
        # the networks run in the episode's dtype, whichever they were trained in (widening is exact)
        for m in (self.controller, self.predictor):
            if m is not None:
                m.to(q0.dtype)
        # every run starts from the trained weights, whatever an earlier run adapted
        self.controller.load_state_dict(self._initial)
        # the predictor runs beside the robot only when it is needed, for adaptation
        self.policy = NeuralPolicy(self.controller, ref.q_ext, q0, self.predictor if self.adapt else None)
        if self.adapt:
            self.controller.begin_adapting()
            opt = torch.optim.Adam if self.adapt_optimizer == "adam" else torch.optim.SGD
            self.opt = opt(self.controller.parameters(), lr=self.adapt_lr)
            self.seen = collections.deque(maxlen=self.adapt_delay + 1)  # (k, q(k), u(k-1), state) of recent steps

    @property
    def u_prev(self) -> torch.Tensor:
        """The latest command (the previous one, for the next step)."""
        return self.policy.u_prev

    @property
    def state(self):
        """The predictor's context state beside the robot (None unless adapting)."""
        return self.policy.state if self.adapt else None

    def act(self, k, q, ref):
        self.policy.q_ref = ref.q_ext  # the step API samples a longer reference as time goes on
        with torch.no_grad():
            return self.policy(k, q)

    def observe(self, k, q, u, q_next, ref):
        if not self.adapt:
            return
        t = time.perf_counter()
        qe = self.policy.q_ref = ref.q_ext
        self.seen.append((k, *self.policy.last))
        if len(self.seen) <= self.adapt_delay:  # no command has reached the robot yet
            return
        j, q_k, u_prev, state = self.seen[0]
        # step j again, with autograd, through the frozen predictor from the state it saw
        q_m, _ = self.predictor.step(self.policy.command(j, q_k, u_prev), q_k, state)
        if self.adapt_error == "model":
            loss = model_loss(qe[j + 1], q_m, self.frame).sum()
        else:
            # surrogate whose gradient in u is -J^T e with e the measured world-frame error
            e = qe[k + 1] - q_next
            e = torch.cat((e[..., :2], wrap_angle(e[..., 2:])), -1)
            loss = -(e.detach() * q_m).sum()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if all(torch.isfinite(p.grad).all() for p in self.controller.parameters() if p.grad is not None):
            self.opt.step()
        self.compute_time_s += time.perf_counter() - t
