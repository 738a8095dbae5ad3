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


def test_tracking_front_lies_below_every_controller():
    """The open-loop optimum from q(0) is a lower bound: at its weight its objective is below Kanayama's run, more
    weight buys smoother commands at more tracking error, and its terms are tracking_metrics'."""
    import tracking_front

    from mobile_nn.baselines import Kanayama, _lemniscate_setup, _run

    plant, ref, q0 = _lemniscate_setup()
    lo, hi = (tracking_front.optimum(w, plant, ref, q0) for w in (0.002, 0.01))
    _, k = _run(Kanayama(), plant, ref, q0)
    assert lo["mse"] + 0.002 * lo["smoothness"] < k["mse"] + 0.002 * k["control_smoothness"]
    assert hi["mse"] + 0.01 * hi["smoothness"] < k["mse"] + 0.01 * k["control_smoothness"]
    assert lo["mse"] < hi["mse"] and lo["smoothness"] > hi["smoothness"]


def test_tracking_terms_are_the_metrics():
    import torch

    from mobile_nn.metrics import tracking_metrics, tracking_terms

    g = torch.Generator().manual_seed(0)
    q_ref, q, u = torch.randn(11, 3, generator=g), torch.randn(11, 3, generator=g), torch.randn(10, 2, generator=g)
    d2, th2, du = tracking_terms(q_ref, q, u)
    m = tracking_metrics(q_ref, q, u)
    assert float((d2 + th2).mean()) == m["mse"] and float((du ** 2).sum(-1).mean()) == m["control_smoothness"]
    assert float(th2.max()) <= torch.pi ** 2  # the heading error is wrapped
