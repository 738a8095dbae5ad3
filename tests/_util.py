"""Helpers shared by the tests that run scripts/train.py in a subprocess."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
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
