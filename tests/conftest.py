"""Shared fixtures: import path, small building blocks, and one smoke run of scripts/train.py."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import torch  # noqa: E402

TRAIN = REPO / "scripts" / "train.py"


def train_env() -> dict:
    """The caller's environment without HYDRA_FULL_ERROR (so errors are one-liners)."""
    env = dict(os.environ)
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def train_cmd(run_dir: Path, *overrides: str) -> list[str]:
    return [sys.executable, str(TRAIN), *overrides, f"hydra.run.dir={run_dir}", "progress=false"]


def run_train(run_dir: Path, *overrides: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run scripts/train.py in a subprocess from the repo root and capture its output."""
    return subprocess.run(train_cmd(run_dir, *overrides), cwd=REPO, env=train_env(),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> Path:
    """One ``experiment=smoke`` run shared by the output tests; returns its run dir."""
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    proc = run_train(run_dir, "experiment=smoke")
    assert proc.returncode == 0, f"smoke run failed ({proc.returncode}):\n{proc.stderr[-4000:]}"
    assert (run_dir / "metrics.json").is_file()
    return run_dir


@pytest.fixture(scope="session")
def smoke_metrics(smoke_run) -> dict:
    return json.loads((smoke_run / "metrics.json").read_text())


# ---------------------------------------------------------------- small in-process parts
@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny networks: one intra-op thread is fastest and keeps results reproducible."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def robot():
    from mobile_nn.robot import Unicycle

    return Unicycle(L=0.306, Ts=0.1)


@pytest.fixture
def excitation():
    from mobile_nn.signals import HybridPRBS

    return HybridPRBS(n_patterns=30, n_sequences=2, batch=2000)


@pytest.fixture
def scaling(robot, excitation):
    from mobile_nn.scaling import Scaling

    return Scaling.from_design(excitation.u_range, excitation.box, robot.Ts, robot.L)


@pytest.fixture
def data(robot, excitation):
    return excitation.generate(robot, torch.Generator().manual_seed(0))
