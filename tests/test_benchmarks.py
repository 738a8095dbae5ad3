"""The issue-6 benchmark scripts run (tiny sizes) and write their JSON; no timing asserts."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = ["time_to_target", "rollout_throughput", "population_scaling"]
sys.path.insert(0, str(REPO / "benchmarks"))
from _common import NUMPY_REF  # noqa: E402  (where the benchmarks look for the NumPy reference)

#: benchmarks whose baseline is the NumPy reference, which lives outside this repository
NEEDS_REF = {"time_to_target"}
#: extra flags of a benchmark's smoke run, and the JSON key each must add
EXTRA = {"rollout_throughput": (["--profile"], "profile")}


@pytest.mark.parametrize("name", BENCH)
def test_benchmark_smoke(name, tmp_path):
    if name in NEEDS_REF and (NUMPY_REF is None or not NUMPY_REF.is_file()):
        pytest.skip(f"{name} times the NumPy reference, which is not part of this repository: set "
                    f"MOBILE_NN_NUMPY_REF to its numpy_ref.py" + (f" ({NUMPY_REF} is absent)" if NUMPY_REF else ""))
    out = tmp_path / f"{name}.json"
    flags, key = EXTRA.get(name, ([], None))
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / f"{name}.py"), "--quick", *flags, "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(out.read_text())
    for k in ("value", "unit", "target", "meets", "machine"):
        assert k in d, k
    assert isinstance(d["meets"], bool)
    assert any(k.startswith("raw") for k in d)
    assert d["machine"]["nproc"] >= 1 and "loadavg_start" in d["machine"]
    if key is not None:
        assert d[key] and all(0 <= o["self_share"] <= 1 for o in d[key]), d[key]


def test_stop_at_mse_validation():
    from mobile_nn.optim import StageConfig

    assert StageConfig(stop_at_mse=0.003).stop_at_mse == 0.003
    for bad in (0, -1.0, float("nan"), True):
        with pytest.raises(ValueError):
            StageConfig(stop_at_mse=bad)
