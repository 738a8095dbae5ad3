"""Figures matching the paper's figures 5-11 (matplotlib figures outside pyplot, PNG through Agg)."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from .checkpoint import atomic_write_bytes
from .robot import wheels_to_body, wrap_angle

__all__ = ["new_figure", "excitation_figure", "predictor_figure", "mse_figure", "tracking_figure",
           "controls_figure", "errors_figure", "save_figure"]


def new_figure(nrows: int = 1, ncols: int = 1, figsize=None, dpi=None, **kw):
    """A figure and its axes (``Figure.subplots``) on its own Agg canvas, outside pyplot: nothing to close.
    matplotlib is imported here, at the first figure, not with the package: it is ~0.3 s of every start-up,
    runs that draw nothing (``figures=false``, a bad input) included."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)  # without it, tight_layout draws the whole figure once more to find a renderer
    return fig, fig.subplots(nrows, ncols, **kw)


def save_figure(fig, path: Path) -> bytes:
    """Write ``fig`` as a PNG (atomically) and return the PNG's bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)  # laid out by tight_layout already
    atomic_write_bytes(path, buf.getvalue())
    return buf.getvalue()


def _wheels_figure(u: np.ndarray, Ts: float, L: float, titles: tuple[str, str], step: bool):
    """(a) the wheel speeds, (b) the linear and angular velocity (eq. 2-3)."""
    t = np.arange(len(u)) * Ts
    vw = wheels_to_body(torch.as_tensor(u), L).numpy()
    fig, ax = new_figure(2, 1, figsize=(7, 5), sharex=True)
    curves = (((u[:, 0], "$V_R$"), (u[:, 1], "$V_L$")), ((vw[:, 0], "$V_l$ (m/s)"), (vw[:, 1], r"$V_\omega$ (rad/s)")))
    kw = {"where": "post"} if step else {}
    for a, title, pair in zip(ax, titles, curves):
        for y, label in pair:
            (a.step if step else a.plot)(t, y, label=label, **kw)
        a.set_title(title)
        a.legend()
    ax[0].set_ylabel("wheel speed (m/s)")
    ax[1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def excitation_figure(u: np.ndarray, Ts: float, L: float):
    """Fig. 5: (a) the PRBS wheel speeds, (b) the linear and angular velocity."""
    return _wheels_figure(u, Ts, L, ("Fig. 5a: hybrid PRBS excitation", "Fig. 5b: linear and angular velocity"), True)


def predictor_figure(q_true: np.ndarray, q_pred: np.ndarray, Ts: float, title: str):
    """Fig. 6 / 8: predictor output against the robot for x, y and theta."""
    t = np.arange(1, len(q_true)) * Ts
    fig, ax = new_figure(3, 1, figsize=(7, 7), sharex=True)
    for i, name in enumerate(("x (m)", "y (m)", r"$\theta$ (rad)")):
        ax[i].plot(t, q_true[1:, i], label="robot", lw=2)
        ax[i].plot(t, q_pred[:, i], "--", label="predictor")
        ax[i].set_ylabel(name)
    ax[0].set_title(title)
    ax[0].legend()
    ax[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def mse_figure(curves: dict[str, list[float]], targets: dict[str, float] | None = None):
    """Fig. 7: MSE against epoch for each training stage, log scale."""
    fig, ax = new_figure(1, len(curves), figsize=(4.2 * len(curves), 3.4), squeeze=False)
    for a, (name, h) in zip(ax[0], curves.items()):
        if len(h):
            a.semilogy(np.arange(1, len(h) + 1), h)
        if targets and name in targets:
            a.axhline(targets[name], color="k", ls=":", label=f"paper {targets[name]:g}")
            a.legend()
        a.set(title=name, xlabel="epoch", ylabel="MSE")
    fig.tight_layout()
    return fig


def tracking_figure(q_ref: np.ndarray, q: np.ndarray, Ts: float):
    """Fig. 9: (a) reference and actual path, (b) reference and actual heading."""
    t = np.arange(len(q)) * Ts
    fig, ax = new_figure(1, 2, figsize=(10, 4.2))
    ax[0].plot(q_ref[:, 0], q_ref[:, 1], "k--", label="reference")
    ax[0].plot(q[:, 0], q[:, 1], label="robot")
    ax[0].plot(q[0, 0], q[0, 1], "o", label="start")
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].set(xlabel="x (m)", ylabel="y (m)", title="Fig. 9a: path")
    ax[0].legend()
    ax[1].plot(t, q_ref[:, 2], "k--", label="reference")
    ax[1].plot(t, q[:, 2], label="robot")
    ax[1].set(xlabel="time (s)", ylabel=r"$\theta$ (rad)", title="Fig. 9b: heading")
    ax[1].legend()
    fig.tight_layout()
    return fig


def controls_figure(u: np.ndarray, Ts: float, L: float):
    """Fig. 10: (a) wheel speeds, (b) linear and angular velocity of the controller."""
    return _wheels_figure(u, Ts, L, ("Fig. 10a: wheel speeds", "Fig. 10b: linear and angular velocity"), False)


def errors_figure(q_ref: np.ndarray, q: np.ndarray, Ts: float):
    """Fig. 11: x, y and heading errors."""
    t = np.arange(len(q)) * Ts
    e = q_ref - q
    e[:, 2] = wrap_angle(torch.as_tensor(e[:, 2])).numpy()
    fig, ax = new_figure(3, 1, figsize=(7, 6), sharex=True)
    for i, (name, sub) in enumerate(zip(("x error (m)", "y error (m)", r"$\theta$ error (rad)"), "abc")):
        ax[i].plot(t, e[:, i])
        ax[i].axhline(0, color="k", lw=0.5)
        ax[i].set(ylabel=name, title=f"Fig. 11{sub}")
    ax[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def per_period_figure(per_period_rmse: list[float]):
    """Position RMSE of each period: does the error fall while the controller adapts?"""
    fig, ax = new_figure(figsize=(5, 3.2))
    ax.semilogy(np.arange(1, len(per_period_rmse) + 1), per_period_rmse, "o-")
    ax.set(xlabel="period", ylabel="position RMSE (m)", title="error per period",
           xticks=np.arange(1, len(per_period_rmse) + 1))
    fig.tight_layout()
    return fig
