"""Shared helpers of the issue-6 benchmarks: machine description, interleaved timing of
subprocess commands, JSON output."""
from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mobile_nn.checkpoint import write_json

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results"
TRAIN = REPO / "scripts" / "train.py"
# the NumPy reference of the paper's recipe is not part of this repository: point
# MOBILE_NN_NUMPY_REF at its numpy_ref.py to run the benchmarks that time it
NUMPY_REF = Path(os.environ["MOBILE_NN_NUMPY_REF"]) if os.environ.get("MOBILE_NN_NUMPY_REF") else None


def machine() -> dict:
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return {"nproc": os.cpu_count(), "cpu": cpu, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "loadavg_start": list(os.getloadavg())}


def run_timed(cmd: list[str], cwd=REPO, timeout: float = 3600) -> tuple[float, subprocess.CompletedProcess]:
    """Wall time of a subprocess (from just before it starts until it exits)."""
    env = dict(os.environ)
    env.pop("HYDRA_FULL_ERROR", None)
    t = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    dt = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return dt, r


def train_cmd(run_dir: Path, *overrides: str) -> list[str]:
    return [sys.executable, str(TRAIN), *overrides, f"hydra.run.dir={run_dir}", "progress=false"]


def ref_cmd(*args: str, json_out: Path | None = None) -> list[str]:
    if NUMPY_REF is None or not NUMPY_REF.is_file():
        sys.exit(f"error: this benchmark times the NumPy reference: set MOBILE_NN_NUMPY_REF to its numpy_ref.py"
                 + (f" ({NUMPY_REF} is absent)" if NUMPY_REF else ""))
    cmd = [sys.executable, str(NUMPY_REF), *args]
    return cmd + (["--json", str(json_out)] if json_out else [])


def median(xs) -> float:
    return float(np.median(np.asarray(xs, dtype=np.float64)))


def write_result(name: str, result: dict, out: str | None = None) -> Path:
    result = dict(result)
    result.setdefault("machine", machine())
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    path = Path(out) if out else RESULTS / f"{name}.json"
    write_json(path, result)  # atomic: a reader never sees half a result
    return path


def table(rows: list[tuple], header: tuple) -> str:
    cols = [header] + [tuple(str(c) for c in r) for r in rows]
    w = [max(len(r[i]) for r in cols) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in cols]
    lines.insert(1, "  ".join("-" * x for x in w))
    return "\n".join(lines)
