"""The issue-6 benchmark scripts run (tiny sizes) and write their JSON; no timing asserts."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = ["time_to_target", "same_recipe", "rollout_throughput", "population_scaling"]


@pytest.mark.parametrize("name", BENCH)
def test_benchmark_smoke(name, tmp_path):
    out = tmp_path / f"{name}.json"
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / f"{name}.py"), "--quick", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(out.read_text())
    for k in ("value", "unit", "target", "meets", "machine"):
        assert k in d, k
    assert isinstance(d["meets"], bool)
    assert any(k.startswith("raw") for k in d)
    assert d["machine"]["nproc"] >= 1 and "loadavg_start" in d["machine"]


def test_fast_closed_loop_matches_eager():
    import torch

    from mobile_nn.control import closed_loop, fast_closed_loop
    from mobile_nn.models.elman import ModifiedElman
    from mobile_nn.models.mlp import MLPController
    from mobile_nn.robot import Unicycle
    from mobile_nn.scaling import Scaling
    from mobile_nn.trajectories import Lemniscate

    robot = Unicycle()
    sc = Scaling.from_design((-0.4, 1.4), [[-0.25, -1.25, -4.85], [1.75, 1.25, 2.05]], robot.Ts, robot.L)
    ctrl = MLPController(sc, generator=torch.Generator().manual_seed(1))
    pred = ModifiedElman(sc, generator=torch.Generator().manual_seed(2))
    traj = Lemniscate()
    ref = traj.reference(30, robot.Ts, lookahead=8)
    q0 = torch.tensor(traj.start_pose(), dtype=torch.float64) + 0.05 * torch.randn(
        5, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    ro = closed_loop(ctrl, robot, ref, q0)
    qm, _ = pred.record_states(ro.u, ro.q)
    q, u, m = fast_closed_loop(ctrl, pred, robot, ref, q0, dtype=torch.float64)
    assert torch.allclose(q, ro.q, atol=1e-10) and torch.allclose(u, ro.u, atol=1e-10)
    assert torch.allclose(m, qm, atol=1e-10)


def test_scripted_closed_loop_is_bitwise_the_eager_one():
    import torch

    from mobile_nn.control import _closed_loop_eager, _refs, closed_loop
    from mobile_nn.models.mlp import MLPController
    from mobile_nn.robot import Unicycle
    from mobile_nn.scaling import Scaling
    from mobile_nn.trajectories import Lemniscate

    robot = Unicycle()
    sc = Scaling.from_design((-0.4, 1.4), [[-0.25, -1.25, -4.85], [1.75, 1.25, 2.05]], robot.Ts, robot.L)
    ctrl = MLPController(sc, generator=torch.Generator().manual_seed(1))
    ref = Lemniscate().reference(40, robot.Ts, lookahead=8)
    q0 = torch.tensor(Lemniscate().start_pose(), dtype=torch.float64).expand(4, 3) + 0.01
    a = closed_loop(ctrl, robot, ref, q0)
    qr1, qr2 = _refs(ref, ref.n_steps)
    with torch.no_grad():
        b = _closed_loop_eager(ctrl, robot, qr1, qr2, q0, ref.n_steps)
    assert torch.equal(a.q, b.q) and torch.equal(a.u, b.u) and torch.equal(a.u_prev, b.u_prev)


def test_stop_at_mse_validation():
    from mobile_nn.optim import StageConfig

    assert StageConfig(stop_at_mse=0.003).stop_at_mse == 0.003
    for bad in (0, -1.0, float("nan"), True):
        with pytest.raises(ValueError):
            StageConfig(stop_at_mse=bad)
