"""Tune the Kanayama baseline's default gains once, on a grid.

The paper's robot (L = 0.306 m, Ts = 0.1 s) drives one period (100 samples) of the
paper's lemniscate from the paper's start pose q(0) = [0.75, -0.1, pi/2]; the score is
the tracking MSE of :func:`mobile_nn.metrics.tracking_metrics` of a nominal run of
:func:`mobile_nn.evaluation.run_episode` (mean over k = 1..N of
dx^2 + dy^2 + wrap(dtheta)^2). K_y is critically damped, K_theta^2 / 4, throughout; no
wheel-speed bound. Both target conventions (q_r(k) and q_r(k+1)) are scored; the
defaults in mobile_nn/baselines.py and conf/controller/kanayama.yaml are the best cell of
the ``current`` grid.

    .venv/bin/python benchmarks/tune_kanayama.py            # markdown tables to stdout
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mobile_nn.baselines import Kanayama, _lemniscate_setup, _run  # noqa: E402

K_X = [0.5, 1, 2, 3, 4, 5, 6, 8, 10, 12, 15]
K_THETA = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 15, 20]


def grid(target: str, plant, ref, q0):
    out = {}
    for kx in K_X:
        for kt in K_THETA:
            out[kx, kt] = _run(Kanayama(K_x=kx, K_theta=kt, target=target), plant, ref, q0)[1]["mse"]
    return out


def table(res) -> str:
    best = min(res, key=res.get)
    head = "| K_x \\ K_theta | " + " | ".join(f"{kt:g}" for kt in K_THETA) + " |"
    sep = "|---" * (len(K_THETA) + 1) + "|"
    rows = []
    for kx in K_X:
        cells = []
        for kt in K_THETA:
            s = f"{res[kx, kt]:.2e}"
            cells.append(f"**{s}**" if (kx, kt) == best else s)
        rows.append(f"| {kx:g} | " + " | ".join(cells) + " |")
    return "\n".join([head, sep, *rows])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    plant, ref, q0 = _lemniscate_setup(args.steps)
    ff = _run(Kanayama(K_x=0.0, K_theta=0.0), plant, ref, q0)[1]["mse"]
    print(f"feedforward only (all gains 0): mse = {ff:.4e}\n")
    for target in ("current", "next"):
        res = grid(target, plant, ref, q0)
        kx, kt = min(res, key=res.get)
        print(f"#### target = {target} (K_y = K_theta^2/4), tracking MSE over one period\n")
        print(table(res))
        print(f"\nbest: K_x = {kx:g}, K_theta = {kt:g}, K_y = {kt * kt / 4:g}, "
              f"mse = {res[kx, kt]:.4e}\n")


if __name__ == "__main__":
    main()
