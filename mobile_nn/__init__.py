"""mobile-nn: neural trajectory-tracking control of a differential-drive robot.

A PyTorch reimplementation of "Neural Controller for Nonholonomic Mobile Robot System
Based on Position and Orientation Predictor": a modified Elman predictor identified
offline, and an MLP controller trained online through it."""
__version__ = "0.1.0"


def load_policy(*args, **kwargs):
    """A trained run as a stepping policy; see :func:`mobile_nn.policy.load_policy`
    (imported on first use, so ``import mobile_nn`` stays light)."""
    from .policy import load_policy as _load_policy

    return _load_policy(*args, **kwargs)
