"""Evaluation: scripts/evaluate.py, scenarios, trajectories, replayable rollouts, adaptation."""
from __future__ import annotations

import copy
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from _util import REPO, train_env
from mobile_nn.app import evaluate_main, load_run_models
from mobile_nn.errors import ConfigError
from mobile_nn.evaluation import episode_metrics, evaluate
from mobile_nn.robot import Unicycle, wrap_angle
from mobile_nn.scenarios import Scenario
from mobile_nn.tracking import NeuralTracker
from mobile_nn.trajectories import get, names

EVAL = REPO / "scripts" / "evaluate.py"
TRAJ = [n for n in names() if n != "mixed"]


def run_eval(out, *overrides, timeout=120):
    cmd = [sys.executable, str(EVAL), *overrides, f"hydra.run.dir={out}", "progress=false"]
    return subprocess.run(cmd, cwd=REPO, env=train_env(), capture_output=True, text=True, timeout=timeout)


def _replay(npz):
    plant = Unicycle(L=float(npz["L"]), Ts=float(npz["Ts"]))
    return plant.rollout(torch.as_tensor(npz["q"][0]), torch.as_tensor(npz["u"])).numpy()


@pytest.fixture(scope="module")
def models(smoke_run):
    return load_run_models(smoke_run)


SCENARIOS = {
    "default": {},
    "offset": {"q0_offset": [0.05, -0.05, 0.2]},
    "noise": {"noise_std": [0.01, 0.01, 0.02]},
    "disturbance_step": {"disturbance": {"kind": "step", "value": [0.1, -0.05], "time": 1.0}},
    "disturbance_random": {"disturbance": {"kind": "random", "std": [0.05, 0.05]}},
    "saturation": {"v_max": 0.4},
    "mismatch": {"mismatch": {"L": 0.1, "right_wheel": 0.1, "left_wheel": -0.05}},
    "first_order": {"dynamics": {"kind": "first_order"}},
    "pd": {"dynamics": {"kind": "pd", "kd_v": 1.0, "kd_w": 0.5}},
}


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_scenario_rollout_replays_through_eq4(models, name):
    pred, ctrl = models
    sc = Scenario(periods=0.5, **SCENARIOS[name])
    ep = evaluate(NeuralTracker(ctrl, pred), Unicycle(), get("lemniscate"), sc)
    npz = {"q": ep.q, "u": ep.u, "L": ep.L, "Ts": ep.Ts}
    np.testing.assert_allclose(_replay(npz), ep.q, atol=1e-9)
    assert ep.L == pytest.approx(0.306 * (1 + sc.mismatch.L))
    assert ep.q.shape == (51, 3) and ep.u.shape == (50, 2) and ep.u_cmd.shape == (50, 2)
    if name == "saturation":
        assert np.abs(ep.u).max() <= 0.4 + 1e-12
        assert np.abs(ep.u_cmd).max() > 0.4  # the controller asked for more than it got
    if name == "noise":
        d = ep.q_measured - ep.q
        assert 0.005 < d[:, 0].std() < 0.02 and 0.01 < d[:, 2].std() < 0.04
    else:
        np.testing.assert_array_equal(ep.q_measured, ep.q)
    if name in ("default", "offset"):
        np.testing.assert_array_equal(ep.u, ep.u_cmd)
    if name == "mismatch":
        np.testing.assert_allclose(ep.u, ep.u_cmd * [1.1, 0.95])
    if name == "offset":
        np.testing.assert_allclose(ep.q[0], np.array(get("lemniscate").start_pose()) + [0.05, -0.05, 0.2])
    m = episode_metrics(ep)
    assert m["status"] == "ok" and all(math.isfinite(m[k]) for k in ("tracking.mse", "tracking.final_period_mse"))


def test_first_order_dynamics_lag_the_command(models):
    pred, ctrl = models
    ep = evaluate(NeuralTracker(ctrl, pred), Unicycle(), get("lemniscate"),
                  Scenario(periods=0.5, dynamics={"kind": "first_order", "kp_v": 9.0, "kp_w": 5.0}))
    # a 1 s time constant: the reached wheel speeds trail the commands
    np.testing.assert_array_equal(ep.u[0], [0.0, 0.0])
    assert np.abs(ep.u - ep.u_cmd).mean() > 0.05


def test_per_period_metrics(models):
    pred, ctrl = models
    ep = evaluate(NeuralTracker(ctrl, pred), Unicycle(), get("circle", period=3.0), Scenario(periods=3))
    m = episode_metrics(ep)
    per = m["tracking.per_period_position_rmse"]
    assert len(per) == 3 and m["tracking.final_period_position_rmse"] == per[-1]
    e = ep.q_ref[1:] - ep.q[1:]
    last = e[-30:]
    assert m["tracking.final_period_position_rmse"] == pytest.approx(np.sqrt((last[:, :2] ** 2).sum(1).mean()))
    assert m["tracking.final_period_mse"] == m["tracking.per_period_mse"][-1]


def test_adaptation_changes_weights_and_resets(models):
    pred, ctrl = models
    before = {k: v.clone() for k, v in ctrl.state_dict().items()}
    tr = NeuralTracker(ctrl, pred, adapt=True, adapt_lr=1e-3, adapt_optimizer="adam")
    p_before = {k: v.clone() for k, v in pred.state_dict().items()}
    ep1 = evaluate(tr, Unicycle(), get("lemniscate"), Scenario(periods=0.3))
    assert any(not torch.equal(before[k], v) for k, v in ctrl.state_dict().items())
    assert all(torch.equal(p_before[k], v) for k, v in pred.state_dict().items())  # predictor frozen
    ep2 = evaluate(tr, Unicycle(), get("lemniscate"), Scenario(periods=0.3))
    np.testing.assert_array_equal(ep1.q, ep2.q)  # each run restarts from the trained weights
    with pytest.raises(ValueError):
        NeuralTracker(ctrl, None, adapt=True)


def test_delayed_adaptation_credits_the_error_to_the_command_that_caused_it(models):
    """adapt_delay=1: nothing is learned from the first step (its command has not moved the
    robot yet); then the error measured at k+1 updates the weights through the command of
    step k - 1, from the pose and predictor state that step saw."""
    pred, ctrl = models
    ctrl = copy.deepcopy(ctrl)
    ref, plant = get("lemniscate").reference(10, 0.1), Unicycle()
    q0 = torch.tensor(get("lemniscate").start_pose(), dtype=torch.float64)
    tr = NeuralTracker(ctrl, pred, adapt=True, adapt_lr=0.05, adapt_optimizer="sgd", adapt_delay=1)
    tr.reset(q0, ref)
    w0 = {k: v.detach().clone() for k, v in ctrl.named_parameters()}
    u0 = tr.act(0, q0, ref)
    q1 = plant.step(q0, u0)
    tr.observe(0, q0, u0, q1, ref)
    assert all(torch.equal(v, w0[k]) for k, v in ctrl.named_parameters())
    u1 = tr.act(1, q1, ref)
    q2 = plant.step(q1, u1)
    # expected: one SGD step on -(e(2) . q_m(1)), q_m(1) the prediction from step 0's command
    before = copy.deepcopy(ctrl)
    u = before(before.features(q0, ref.q_ext[1], ref.q_ext[2], torch.zeros(2, dtype=torch.float64)))
    q_m, _ = pred.step(u, q0, pred.initial_state(()))
    e = ref.q_ext[2] - q2
    e = torch.cat((e[:2], wrap_angle(e[2:])))
    grads = torch.autograd.grad(-(e * q_m).sum(), list(before.parameters()))
    tr.observe(1, q1, u1, q2, ref)
    for (k, v), g in zip(ctrl.named_parameters(), grads):
        torch.testing.assert_close(v.detach(), w0[k] - 0.05 * g, rtol=1e-12, atol=1e-14)
    assert any(not torch.equal(v, w0[k]) for k, v in ctrl.named_parameters())
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="adapt_delay"):
            NeuralTracker(ctrl, pred, adapt=True, adapt_delay=bad)


def test_evaluate_script_outputs(smoke_run, tmp_path):
    out = tmp_path / "ev"
    proc = run_eval(out, f"run={smoke_run}", "trajectory=circle", "trajectory.radius=0.5", "trajectory.period=4",
                    "scenario.periods=2", "scenario.noise_std=[0.001,0.001,0.002]", "animate=true")
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    for k in ("tracking.mse", "tracking.position_rmse", "tracking.final_period_mse",
              "tracking.final_period_position_rmse", "tracking.control_effort", "tracking.control_smoothness"):
        assert isinstance(m[k], float), k
    assert isinstance(m["tracking.per_period_position_rmse"], list) and len(m["tracking.per_period_position_rmse"]) == 2
    assert m["trajectory"] == "circle" and m["controller"] == "neural"
    npz = np.load(out / "rollout.npz")
    assert set(npz.files) >= {"t", "q", "q_ref", "u", "u_cmd", "q_measured", "Ts", "L"}
    assert npz["q"].shape == (81, 3)
    np.testing.assert_allclose(_replay(npz), npz["q"], atol=1e-9)
    # the reference is the circle asked for
    r = np.hypot(npz["q_ref"][:, 0] - 0.75, npz["q_ref"][:, 1])
    np.testing.assert_allclose(r, 0.5, atol=1e-9)
    assert {"fig09_tracking.png", "fig10_controls.png", "fig11_errors.png"} <= {p.name for p in (out / "figures").iterdir()}
    assert (out / "rollout.gif").stat().st_size > 10_000
    assert any((out / "tb").iterdir())


@pytest.mark.parametrize("traj", TRAJ)
def test_every_trajectory_evaluates(models, traj):
    pred, ctrl = models
    tr = get(traj)
    ep = evaluate(NeuralTracker(ctrl, pred), Unicycle(), tr, Scenario(periods=0.2))
    assert np.isfinite(ep.q).all()
    np.testing.assert_allclose(ep.q[0], tr.start_pose())


def test_q0_override_is_the_start_pose(models):
    pred, ctrl = models
    ep = evaluate(NeuralTracker(ctrl, pred), Unicycle(), get("circle", q0=[1.0, 0.2, 0.3]), Scenario(periods=0.1))
    np.testing.assert_allclose(ep.q[0], [1.0, 0.2, 0.3])


def _eval_cfg(*overrides):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        return compose("evaluate", overrides=list(overrides))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_a_run_evaluates_in_either_dtype(policy_run, tmp_path, dtype):
    """Evaluation casts the run's networks to its own dtype, whichever the run trained in,
    and tracks as the run's own closed loop did (float32 rounding apart)."""
    mse = evaluate_main(_eval_cfg(f"run={policy_run}", f"dtype={dtype}", "figures=false"), tmp_path / "out")
    assert mse == pytest.approx(json.loads((policy_run / "metrics.json").read_text())["tracking.mse"], rel=1e-4)


BAD = [
    ("scenario.noise_std=[-0.1,0,0]", "scenario.noise_std"),
    ("scenario.v_max=-1", "scenario.v_max"),
    ("scenario.v_max=0", "scenario.v_max"),
    ("scenario.periods=0", "scenario.periods"),
    ("scenario.periods=nan", "scenario.periods"),
    ("scenario.mismatch.L=-1.5", "scenario.mismatch.L"),
    ("scenario.disturbance.kind=sometimes", "scenario.disturbance.kind"),
    ("scenario.dynamics.kind=rocket", "scenario.dynamics.kind"),
    ("trajectory.period=inf", "trajectory.period"),
    ("trajectory.q0=[0,0]", "trajectory.q0"),
    ("trajectory=circle|trajectory.radius=-1", "trajectory.radius"),
    ("trajectory=waypoints|trajectory.points=[[0,0]]", "trajectory.points"),
    ("trajectory=waypoints|trajectory.points=[[0,0],[0,0],[1,1]]", "trajectory.points"),
    ("trajectory=waypoints|trajectory.points=[[0,0],[1,nan]]", "trajectory.points"),
    ("trajectory=mixed", "trajectory=mixed"),
    ("robot.Ts=0", "robot.Ts"),
    ("controller.adapt_lr=0", "controller.adapt_lr"),
]


@pytest.mark.parametrize("override, key", BAD, ids=[b[0] for b in BAD])
def test_bad_evaluation_input_is_a_config_error(smoke_run, tmp_path, override, key):
    cfg = _eval_cfg(f"run={smoke_run}", *override.split("|"))
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace(".", r"\.")):
        evaluate_main(cfg, tmp_path / "out")
    assert not (tmp_path / "out" / "metrics.json").exists()


# Bad evaluation input on the command line: tests/test_bad_inputs.py (in process, and a
# subset through scripts/evaluate.py).


def test_missing_or_incompatible_checkpoint(smoke_run, tmp_path):
    import shutil

    from mobile_nn.errors import CheckpointError

    broken = tmp_path / "broken"
    shutil.copytree(smoke_run, broken)
    (broken / "controller.pt").unlink()
    with pytest.raises(CheckpointError, match="controller.pt"):
        load_run_models(broken)
    shutil.copy(smoke_run / "predictor.pt", broken / "controller.pt")
    with pytest.raises(CheckpointError, match="wrong kinds"):
        load_run_models(broken)
    proc = run_eval(tmp_path / "out", f"run={broken}")
    assert proc.returncode != 0 and len([ln for ln in proc.stderr.splitlines() if ln.strip()]) == 1


def test_mixed_reference_batch():
    ref, q0, first = get("mixed", n=6, steps=40).batch(0.1, run_seed=3)
    assert ref.q_ext.shape[:2] == (6, 49) and q0.shape == (6, 3)
    np.testing.assert_allclose(first.q_ext.numpy(), ref.q_ext[0].numpy())
    np.testing.assert_allclose(q0[0].numpy(), get("lemniscate").start_pose())
    again, q0b, _ = get("mixed", n=6, steps=40).batch(0.1, run_seed=3)
    assert torch.equal(again.q_ext, ref.q_ext) and torch.equal(q0, q0b)
    other, _, _ = get("mixed", n=6, steps=40).batch(0.1, run_seed=4)
    assert not torch.equal(other.q_ext, ref.q_ext)
