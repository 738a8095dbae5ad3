"""Helpers shared by the tests that run scripts/train.py in a subprocess."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
TRAIN = REPO / "scripts" / "train.py"
#: the shared smoke run's overrides: the README's ``predictor=elman trajectory=lemniscate``
#: (the default groups, named) on the smoke config
SMOKE_RUN_OVERRIDES = ("predictor=elman", "trajectory=lemniscate", "experiment=smoke")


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


def once_per_session(tmp_path_factory, name: str, make: Callable[[Path], None]) -> Path:
    """``make(run_dir)`` once for the whole test session, for session and module fixtures:
    with pytest-xdist the workers share one result (the first to get here trains, the
    others wait for it) instead of each training its own copy of the same runs."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        run_dir = tmp_path_factory.mktemp(name) / "run"
        make(run_dir)
        return run_dir
    from filelock import FileLock

    root = tmp_path_factory.getbasetemp().parent  # the session's dir, above every worker's own
    run_dir, done = root / name / "run", root / name / "done"
    (root / name).mkdir(exist_ok=True)
    with FileLock(str(root / name / "lock")):
        if not done.exists():
            if run_dir.exists():  # a worker that failed before left a partial run
                shutil.rmtree(run_dir)
            make(run_dir)
            done.touch()
    return run_dir


def dtype_tol(x, f64: float, f32: float) -> float:
    """The tolerance between two ways of computing ``x`` (a tensor or an array): ``f64`` for
    float64 data, ``f32`` for float32, whose rounding is 2^29 times coarser."""
    return f64 if str(x.dtype).endswith("float64") else f32
