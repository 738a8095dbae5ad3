"""Shared fixtures: import path, small building blocks, and one smoke run of scripts/train.py."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO, REPO / "tests"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

import torch  # noqa: E402

from _util import SMOKE_RUN_OVERRIDES, once_per_session, run_train  # noqa: E402


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> Path:
    """One ``experiment=smoke`` run shared by the output tests; returns its run dir. It names
    the default groups explicitly, as the README's command does (tests/test_config.py)."""
    def make(run_dir):
        proc = run_train(run_dir, *SMOKE_RUN_OVERRIDES)
        assert proc.returncode == 0, f"smoke run failed ({proc.returncode}):\n{proc.stderr[-4000:]}"
        assert (run_dir / "metrics.json").is_file()
        # beside the run dir, for test_console's look at what the run printed
        (run_dir.parent / "stdout.txt").write_text(proc.stdout)
        (run_dir.parent / "stderr.txt").write_text(proc.stderr)
    return once_per_session(tmp_path_factory, "smoke", make)


#: a smoke run whose controller drives well enough for the policy / export / env tests
POLICY_RUN_OVERRIDES = ("experiment=smoke", "dtype=float64", "figures=false", "controller.epochs=60", "controller.train_periods=1",
                        "identification.restart_epochs=10")  # a predictor good enough to drive with


@pytest.fixture(scope="session")
def policy_run(tmp_path_factory) -> Path:
    """One short training run shared by test_policy, test_export and test_env."""
    def make(run_dir):
        proc = run_train(run_dir, *POLICY_RUN_OVERRIDES, timeout=600)
        assert proc.returncode == 0, f"training failed ({proc.returncode}):\n{proc.stderr[-4000:]}"
    return once_per_session(tmp_path_factory, "policy", make)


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
