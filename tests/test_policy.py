"""mobile_nn.load_policy / Policy: the step API outside the trainer."""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import mobile_nn  # noqa: E402
from mobile_nn.errors import CheckpointError  # noqa: E402
from mobile_nn.policy import Policy, build_trajectory, load_policy  # noqa: E402
from mobile_nn.robot import Unicycle  # noqa: E402
from mobile_nn.tracking import NeuralTracker  # noqa: E402
from mobile_nn.trajectories import Lemniscate  # noqa: E402

#: one trained run shared by test_policy, test_export and test_env (same directory)


@pytest.fixture
def broken_dir(policy_run, tmp_path) -> Path:
    """A copy of the run's checkpoint/config files to break in a test."""
    d = tmp_path / "run"
    d.mkdir()
    for name in ("controller.pt", "predictor.pt", "config.yaml", "rollout.npz"):
        (d / name).write_bytes((policy_run / name).read_bytes())
    return d


def _one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert msg and "\n" not in msg, f"not a one-line message: {msg!r}"
    return msg


# ---------------------------------------------------------------- loading
def test_load_policy_rebuilds_run(policy_run):
    pol = mobile_nn.load_policy(policy_run)
    assert isinstance(pol, Policy)
    assert pol.Ts == pytest.approx(0.1) and pol.L == pytest.approx(0.306)
    assert isinstance(pol.trajectory, Lemniscate) and pol.trajectory.period == 10.0
    assert pol.start_pose == pytest.approx([0.75, -0.1, math.pi / 2])
    assert pol.predictor is not None and pol.controller.hidden == 11
    assert pol.dtype == torch.float64 and not pol.adapt


def test_mobile_nn_import_stays_light():
    code = "import sys, mobile_nn; assert 'mobile_nn.policy' not in sys.modules; assert callable(mobile_nn.load_policy)"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)


def test_step_reproduces_the_runs_closed_loop(policy_run):
    """Driving the plant with Policy.step gives the run's own evaluation rollout."""
    ro = np.load(policy_run / "rollout.npz")
    pol = load_policy(policy_run)
    plant = Unicycle(L=float(ro["L"]), Ts=float(ro["Ts"]))
    q = torch.tensor(ro["q"][0])
    pol.reset(q)
    us = []
    for k in range(ro["u"].shape[0]):
        vr, vl = pol.step(q.tolist(), k * pol.Ts)
        assert isinstance(vr, float) and isinstance(vl, float)
        us.append((vr, vl))
        q = plant.step(q, torch.tensor([vr, vl], dtype=torch.float64))
    np.testing.assert_allclose(np.array(us), ro["u"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(q.numpy(), ro["q"][-1], rtol=0, atol=1e-12)


def test_time_maps_to_nearest_sample(policy_run):
    a, b = load_policy(policy_run), load_policy(policy_run)
    a.reset(), b.reset()
    pose = [0.7, -0.05, 1.4]
    for k in range(5):
        assert a.step(pose, k * 0.1) == b.step(pose, k * 0.1 + 0.03 * (-1) ** k)
    assert a.k == 4 and a.sample(0.149) == 1 and a.sample(0.151) == 2


def test_step_without_reset_starts_a_run(policy_run):
    a, b = load_policy(policy_run), load_policy(policy_run)
    b.reset([0.75, -0.1, 1.5])
    assert a.step([0.75, -0.1, 1.5], 0.0) == b.step([0.75, -0.1, 1.5], 0.0)


def test_reset_clears_previous_control(policy_run):
    pol = load_policy(policy_run)
    poses = [[0.75, -0.1, 1.57], [0.76, -0.08, 1.5], [0.78, -0.02, 1.4]]
    first = [pol.step(p, 0.1 * k) for k, p in enumerate(poses)]
    assert pol.u_prev is not None and pol.u_prev.abs().sum() > 0
    pol.reset(poses[0])
    assert float(pol.u_prev.abs().sum()) == 0.0
    assert [pol.step(p, 0.1 * k) for k, p in enumerate(poses)] == first


def test_step_batch_matches_single_steps(policy_run):
    pol = load_policy(policy_run)
    rng = np.random.default_rng(0)
    poses = np.array(pol.start_pose) + rng.normal(0, 0.1, (4, 3))
    singles = [load_policy(policy_run) for _ in range(4)]
    for s, p in zip(singles, poses):
        s.reset(p)
    pol.reset(poses)
    for k in range(3):
        u = pol.step_batch(poses, k * pol.Ts)
        assert isinstance(u, np.ndarray) and u.shape == (4, 2)
        want = np.array([s.step(p, k * pol.Ts) for s, p in zip(singles, poses)])
        np.testing.assert_allclose(u, want, rtol=0, atol=1e-12)
        poses = poses + 0.01
    ut = pol.step_batch(torch.tensor(poses, dtype=torch.float32), 0.3)
    assert isinstance(ut, torch.Tensor) and ut.dtype == torch.float32 and ut.shape == (4, 2)


def test_reference_is_extended_past_one_period(policy_run):
    pol = load_policy(policy_run)
    pol.reset()
    t = 37.3  # 3.7 periods: the reference grows on demand
    pol.step(pol.start_pose, t)
    k = round(t / pol.Ts)
    ref = pol.trajectory.reference(k + 5, pol.Ts)
    torch.testing.assert_close(pol.reference.q_ext[: k + 3], ref.q_ext[: k + 3], rtol=0, atol=1e-12)


def test_user_trajectory_name_object_and_reference(policy_run):
    traj = Lemniscate(period=12.0, amplitude_x=0.5)
    by_obj = load_policy(policy_run, trajectory=traj)
    assert by_obj.trajectory is traj and by_obj.start_pose == pytest.approx(traj.start_pose())
    by_name = load_policy(policy_run, trajectory="lemniscate")
    assert isinstance(by_name.trajectory, Lemniscate)
    ref = traj.reference(20, 0.1)
    fixed = load_policy(policy_run, trajectory=ref)
    fixed.reset()
    by_obj.reset()
    assert fixed.step([0.75, -0.1, 1.5], 1.0) == pytest.approx(by_obj.step([0.75, -0.1, 1.5], 1.0), abs=1e-12)
    with pytest.raises(ValueError, match="past the end"):
        fixed.step([0.75, -0.1, 1.5], 50.0)
    with pytest.raises(ValueError, match="Ts="):
        load_policy(policy_run, trajectory=traj.reference(20, 0.05))


def test_build_trajectory_from_config_sections():
    t = build_trajectory({"_target_": "mobile_nn.trajectories.Lemniscate", "period": 8.0, "centre": [0.0, 0.0]})
    assert isinstance(t, Lemniscate) and t.period == 8.0
    assert build_trajectory({"name": "lemniscate", "period": 9.0}).period == 9.0
    with pytest.raises(ValueError, match="not in the registry"):
        build_trajectory({"_target_": "os.system", "command": "true"})
    with pytest.raises(ValueError, match="unknown trajectory"):
        build_trajectory("no_such_curve")
    with pytest.raises(ValueError):
        build_trajectory({"_target_": "mobile_nn.trajectories.Lemniscate", "no_such_param": 1})


# ---------------------------------------------------------------- online adaptation
def test_adaptation_follows_neural_tracker(policy_run):
    """Policy(adapt=True) is NeuralTracker's online rule, step for step."""
    pol = load_policy(policy_run, adapt=True, adapt_lr=0.05, adapt_optimizer="sgd")
    ref_pol = load_policy(policy_run)
    tracker = NeuralTracker(ref_pol.controller, ref_pol.predictor, adapt=True, adapt_lr=0.05,
                            adapt_optimizer="sgd", frame=pol.tracker.frame,
                            **({"adapt_error": pol.tracker.adapt_error} if hasattr(pol.tracker, "adapt_error") else {}))
    plant = Unicycle(L=pol.L, Ts=pol.Ts)
    ref = pol.trajectory.reference(40, pol.Ts)
    q = torch.tensor(pol.start_pose, dtype=torch.float64) + torch.tensor([0.05, -0.05, 0.1], dtype=torch.float64)
    pol.reset(q)
    tracker.reset(q, ref)
    w0 = pol.controller.V.detach().clone()
    for k in range(30):
        u_pol = pol.step(q.tolist(), k * pol.Ts)
        u = tracker.act(k, q, ref)
        assert u_pol == pytest.approx(u.tolist(), abs=1e-12)
        q_next = plant.step(q, u)
        tracker.observe(k, q, u, q_next, ref)
        q = q_next
    assert not torch.equal(pol.controller.V.detach(), w0), "adaptation did not change the weights"
    assert pol.state is not None and pol.state[0].shape == (pol.predictor.hidden,)
    pol.reset()
    torch.testing.assert_close(pol.controller.V.detach(), w0, rtol=0, atol=0)


def test_no_adaptation_keeps_weights(policy_run):
    pol = load_policy(policy_run)
    w0 = pol.controller.V.detach().clone()
    for k in range(10):
        pol.step([0.7, 0.0, 1.0], k * 0.1)
    assert torch.equal(pol.controller.V.detach(), w0)


# ---------------------------------------------------------------- errors
def test_missing_run_dir(tmp_path):
    with pytest.raises(CheckpointError) as e:
        load_policy(tmp_path / "nope")
    assert "run directory not found" in _one_line(e)


def test_missing_controller(broken_dir):
    (broken_dir / "controller.pt").unlink()
    with pytest.raises(CheckpointError) as e:
        load_policy(broken_dir)
    assert "controller.pt" in _one_line(e)


def test_missing_predictor_only_matters_for_adaptation(broken_dir):
    (broken_dir / "predictor.pt").unlink()
    pol = load_policy(broken_dir)
    assert pol.predictor is None
    pol.step(pol.start_pose, 0.0)
    with pytest.raises(CheckpointError) as e:
        load_policy(broken_dir, adapt=True)
    assert "predictor.pt" in _one_line(e)


def test_missing_config(broken_dir):
    (broken_dir / "config.yaml").unlink()
    with pytest.raises(CheckpointError) as e:
        load_policy(broken_dir)
    assert "config.yaml" in _one_line(e)


def test_config_without_trajectory(broken_dir):
    import yaml

    cfg = yaml.safe_load((broken_dir / "config.yaml").read_text())
    del cfg["trajectory"]
    (broken_dir / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(CheckpointError, match="trajectory"):
        load_policy(broken_dir)
    assert load_policy(broken_dir, trajectory="lemniscate").trajectory.name == "lemniscate"


def test_garbage_checkpoint(broken_dir):
    (broken_dir / "controller.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError) as e:
        load_policy(broken_dir)
    _one_line(e)


def test_incompatible_checkpoint(broken_dir):
    path = broken_dir / "controller.pt"
    payload = torch.load(path, weights_only=True)
    payload["metadata"]["hidden"] = 7  # metadata says 7 hidden units, the weights have 11
    torch.save(payload, path)
    with pytest.raises(CheckpointError) as e:
        load_policy(broken_dir)
    assert "shape" in _one_line(e)
    payload["metadata"]["hidden"] = 11
    payload["metadata"]["kind"] = "transformer"
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="not supported"):
        load_policy(broken_dir)
    del payload["metadata"]["scaling"]
    payload["metadata"]["kind"] = "mlp"
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="scaling"):
        load_policy(broken_dir)


def test_predictor_from_another_run(broken_dir):
    path = broken_dir / "predictor.pt"
    payload = torch.load(path, weights_only=True)
    payload["metadata"]["scaling"]["u_scale"] = 2.0
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="different scalings"):
        load_policy(broken_dir)


@pytest.mark.parametrize("pose, msg", [([1.0, 2.0], r"shape \(3,\)"), ([[0.0, 0.0, 0.0]], "step_batch"),
                                       ([0.0, float("nan"), 0.0], "finite"), ("abc", "numbers")])
def test_bad_pose(policy_run, pose, msg):
    pol = load_policy(policy_run)
    with pytest.raises(ValueError, match=msg):
        pol.step(pose, 0.0)


def test_bad_time_and_batch(policy_run):
    pol = load_policy(policy_run)
    for t in (-1.0, float("nan"), "soon"):
        with pytest.raises(ValueError, match="t must be"):
            pol.step(pol.start_pose, t)
    pol.reset(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="reset"):
        pol.step_batch(np.zeros((2, 3)), 0.0)
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        pol.step_batch(np.zeros(3), 0.0)


def test_bad_arguments(policy_run):
    with pytest.raises(ValueError, match="adapt_lr"):
        load_policy(policy_run, adapt=True, adapt_lr=-1.0)
    with pytest.raises(ValueError, match="adapt_optimizer"):
        load_policy(policy_run, adapt=True, adapt_optimizer="rmsprop")


# ---------------------------------------------------------------- the documented loop
def _doc_block(title: str) -> str:
    text = (REPO / "README.md").read_text()
    section = text.split(f"## {title}", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_documented_10hz_loop_runs(policy_run, monkeypatch):
    """The README's control-loop example, with a simulated robot and a fake clock."""
    code = _doc_block("Use it on a robot")
    assert len(code.strip().splitlines()) <= 12
    code = re.sub(r'load_policy\("[^"]*"\)', f"load_policy({str(policy_run)!r})", code)
    import time

    clock = {"now": 1000.0}
    monkeypatch.setattr(time, "monotonic", lambda: clock["now"])
    monkeypatch.setattr(time, "sleep", lambda s: clock.__setitem__("now", clock["now"] + max(0.0, s)))
    plant = Unicycle()
    robot = {"q": torch.tensor([0.75, -0.1, math.pi / 2], dtype=torch.float64), "sent": []}

    def read_pose():
        return robot["q"].tolist()

    def send_wheel_speeds(vr, vl):
        robot["sent"].append((vr, vl))
        robot["q"] = plant.step(robot["q"], torch.tensor([vr, vl], dtype=torch.float64))
        clock["now"] += 0.002  # the command takes a little time

    exec(compile(code, "README.md", "exec"),
         {"read_pose": read_pose, "send_wheel_speeds": send_wheel_speeds, "__name__": "doc"})
    assert len(robot["sent"]) > 100
    assert robot["sent"][-1] == (0.0, 0.0)


def test_reused_pose_buffer_does_not_leak_into_the_state(policy_run):
    """A robot loop that refills one array each step gets the same commands (and the
    same adaptation) as one that passes fresh arrays."""
    a = load_policy(policy_run, adapt=True, adapt_lr=0.05)
    b = load_policy(policy_run, adapt=True, adapt_lr=0.05)
    poses = np.array(a.start_pose) + np.linspace(0, 0.2, 12)[:, None] * np.array([1.0, 0.5, -1.0])
    buf = np.empty(3)
    a.reset(poses[0]), b.reset(poses[0])
    for k, p in enumerate(poses):
        buf[:] = p
        assert a.step(buf, k * 0.1) == b.step(p.copy(), k * 0.1)
