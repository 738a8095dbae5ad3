"""Figures matching the paper's figures 5-11 (matplotlib, Agg backend)."""
from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .checkpoint import atomic_write_bytes  # noqa: E402

__all__ = ["excitation_figure", "predictor_figure", "mse_figure", "tracking_figure",
           "controls_figure", "errors_figure", "save_figure"]


def save_figure(fig, path: Path) -> bytes:
    """Write ``fig`` as a PNG (atomically) and return the PNG's bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
    return buf.getvalue()


def _body(u, L):
    return 0.5 * (u[:, 0] + u[:, 1]), (u[:, 0] - u[:, 1]) / L


def excitation_figure(u: np.ndarray, Ts: float, L: float):
    """Fig. 5: (a) the PRBS wheel speeds, (b) the linear and angular velocity."""
    t = np.arange(len(u)) * Ts
    v, w = _body(u, L)
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].step(t, u[:, 0], where="post", label="$V_R$")
    ax[0].step(t, u[:, 1], where="post", label="$V_L$")
    ax[0].set_ylabel("wheel speed (m/s)")
    ax[0].set_title("Fig. 5a: hybrid PRBS excitation")
    ax[0].legend()
    ax[1].step(t, v, where="post", label="$V_l$ (m/s)")
    ax[1].step(t, w, where="post", label=r"$V_\omega$ (rad/s)")
    ax[1].set_xlabel("time (s)")
    ax[1].set_title("Fig. 5b: linear and angular velocity")
    ax[1].legend()
    fig.tight_layout()
    return fig


def predictor_figure(q_true: np.ndarray, q_pred: np.ndarray, Ts: float, title: str):
    """Fig. 6 / 8: predictor output against the robot for x, y and theta."""
    t = np.arange(1, len(q_true)) * Ts
    fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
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
    fig, ax = plt.subplots(1, len(curves), figsize=(4.2 * len(curves), 3.4), squeeze=False)
    for a, (name, h) in zip(ax[0], curves.items()):
        if len(h):
            a.semilogy(np.arange(1, len(h) + 1), h)
        if targets and name in targets:
            a.axhline(targets[name], color="k", ls=":", label=f"paper {targets[name]:g}")
            a.legend()
        a.set_title(name)
        a.set_xlabel("epoch")
        a.set_ylabel("MSE")
    fig.tight_layout()
    return fig


def tracking_figure(q_ref: np.ndarray, q: np.ndarray, Ts: float):
    """Fig. 9: (a) reference and actual path, (b) reference and actual heading."""
    t = np.arange(len(q)) * Ts
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.2))
    ax[0].plot(q_ref[:, 0], q_ref[:, 1], "k--", label="reference")
    ax[0].plot(q[:, 0], q[:, 1], label="robot")
    ax[0].plot(q[0, 0], q[0, 1], "o", label="start")
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].set_xlabel("x (m)")
    ax[0].set_ylabel("y (m)")
    ax[0].set_title("Fig. 9a: path")
    ax[0].legend()
    ax[1].plot(t, q_ref[:, 2], "k--", label="reference")
    ax[1].plot(t, q[:, 2], label="robot")
    ax[1].set_xlabel("time (s)")
    ax[1].set_ylabel(r"$\theta$ (rad)")
    ax[1].set_title("Fig. 9b: heading")
    ax[1].legend()
    fig.tight_layout()
    return fig


def controls_figure(u: np.ndarray, Ts: float, L: float):
    """Fig. 10: (a) wheel speeds, (b) linear and angular velocity of the controller."""
    t = np.arange(len(u)) * Ts
    v, w = _body(u, L)
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(t, u[:, 0], label="$V_R$")
    ax[0].plot(t, u[:, 1], label="$V_L$")
    ax[0].set_ylabel("wheel speed (m/s)")
    ax[0].set_title("Fig. 10a: wheel speeds")
    ax[0].legend()
    ax[1].plot(t, v, label="$V_l$ (m/s)")
    ax[1].plot(t, w, label=r"$V_\omega$ (rad/s)")
    ax[1].set_xlabel("time (s)")
    ax[1].set_title("Fig. 10b: linear and angular velocity")
    ax[1].legend()
    fig.tight_layout()
    return fig


def errors_figure(q_ref: np.ndarray, q: np.ndarray, Ts: float):
    """Fig. 11: x, y and heading errors."""
    t = np.arange(len(q)) * Ts
    e = q_ref - q
    e[:, 2] = np.arctan2(np.sin(e[:, 2]), np.cos(e[:, 2]))
    fig, ax = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for i, (name, sub) in enumerate(zip(("x error (m)", "y error (m)", r"$\theta$ error (rad)"), "abc")):
        ax[i].plot(t, e[:, i])
        ax[i].axhline(0, color="k", lw=0.5)
        ax[i].set_ylabel(name)
        ax[i].set_title(f"Fig. 11{sub}")
    ax[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def per_period_figure(per_period_rmse: list[float]):
    """Position RMSE of each period: does the error fall while the controller adapts?"""
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(np.arange(1, len(per_period_rmse) + 1), per_period_rmse, "o-")
    ax.set_xlabel("period")
    ax.set_ylabel("position RMSE (m)")
    ax.set_title("error per period")
    ax.set_xticks(np.arange(1, len(per_period_rmse) + 1))
    fig.tight_layout()
    return fig
