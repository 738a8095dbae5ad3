"""An animated GIF of a rollout: the robot as an oriented body with its wheels, the
reference, and the trail (matplotlib's Pillow writer)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .checkpoint import atomic_write_bytes
from .plotting import new_figure

__all__ = ["animate_episode"]


def _body_polygons(q, L):
    """Outline of the chassis and the two wheels at pose q, in world coordinates."""
    x, y, th = q
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    half_w, length = 0.5 * L, 0.75 * L
    chassis = np.array([[-0.35 * length, -half_w], [0.65 * length, -half_w * 0.6], [0.65 * length, half_w * 0.6],
                        [-0.35 * length, half_w]])
    wheel = np.array([[-0.12 * L, -0.03 * L], [0.12 * L, -0.03 * L], [0.12 * L, 0.03 * L], [-0.12 * L, 0.03 * L]])
    return [s @ R.T + [x, y] for s in (chassis, wheel + [0, half_w + 0.03 * L], wheel - [0, half_w + 0.03 * L])]


def animate_episode(ep, path: str | Path, fps: int = 20, max_frames: int = 300) -> None:
    """Write ``path`` (a GIF) animating episode ``ep`` (an evaluation Episode)."""
    from matplotlib.animation import FuncAnimation, PillowWriter  # with the first animation, as in new_figure

    q, qr, L = ep.q, ep.q_ref, ep.L
    step = max(1, int(np.ceil(len(q) / max_frames)))
    frames = list(range(0, len(q), step))
    fig, ax = new_figure(figsize=(5.5, 5.5))
    allxy = np.vstack((q[:, :2], qr[:, :2]))
    lo, hi = allxy.min(0) - 0.3, allxy.max(0) + 0.3
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal")
    ax.plot(qr[:, 0], qr[:, 1], "k--", lw=1, label="reference")
    trail, = ax.plot([], [], "C0", lw=1.5, label="robot")
    target, = ax.plot([], [], "rx")
    patches = [ax.fill([], [], color=c, alpha=a)[0] for c, a in (("C0", 0.6), ("k", 0.9), ("k", 0.9))]
    title = ax.set_title("")
    ax.legend(loc="upper right")

    def draw(i):
        trail.set_data(q[: i + 1, 0], q[: i + 1, 1])
        target.set_data([qr[i, 0]], [qr[i, 1]])
        for p, poly in zip(patches, _body_polygons(q[i], L)):
            p.set_xy(poly)
        title.set_text(f"{ep.controller}   t = {i * ep.Ts:5.1f} s")
        return [trail, target, *patches, title]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    tmp = Path(path).with_suffix(".tmp.gif")
    anim.save(tmp, writer=PillowWriter(fps=fps))
    atomic_write_bytes(path, tmp.read_bytes())
    tmp.unlink()
