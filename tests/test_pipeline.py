"""Outputs of a whole ``experiment=smoke`` run of scripts/train.py, and its determinism."""
import json
import math
import subprocess

import numpy as np
import pytest
import torch

from _util import REPO, dtype_tol, train_cmd, train_env
from mobile_nn.robot import Unicycle

METRIC_KEYS = [
    "predictor.series_parallel_mse", "predictor.parallel_mse", "predictor.validation_parallel_mse",
    "controller.train_mse", "tracking.mse", "tracking.position_rmse", "tracking.max_position_error",
    "tracking.heading_rmse", "tracking.control_effort", "tracking.control_smoothness", "timing_s.total",
]
FIGURES = ["fig05_excitation", "fig06_predictor_series_parallel", "fig07_mse", "fig08_predictor_parallel",
           "fig08_predictor_parallel_heldout", "fig09_tracking", "fig10_controls", "fig11_errors"]


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


@pytest.fixture(scope="module")
def rollout(smoke_run):
    with np.load(smoke_run / "rollout.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("key", METRIC_KEYS)
def test_metrics_keys_are_floats(smoke_metrics, key):
    assert key in smoke_metrics, sorted(smoke_metrics)
    v = smoke_metrics[key]
    assert isinstance(v, float) and math.isfinite(v), (key, v)
    assert v >= 0


def test_metrics_status_and_seed(smoke_metrics):
    assert smoke_metrics["status"] == "ok"
    assert smoke_metrics["seed"] == 0


@pytest.fixture(scope="module")
def run_cfg(smoke_run):
    from omegaconf import OmegaConf

    return OmegaConf.load(smoke_run / "config.yaml")


def test_rollout_arrays(rollout, run_cfg):
    for k in ("t", "q", "q_ref", "u", "Ts", "L"):
        assert k in rollout, sorted(rollout)
    N = rollout["u"].shape[0]
    assert N >= 1
    assert rollout["t"].shape == (N + 1,)
    assert rollout["q"].shape == (N + 1, 3)
    assert rollout["q_ref"].shape == (N + 1, 3)
    assert rollout["u"].shape == (N, 2)
    Ts, L = float(rollout["Ts"]), float(rollout["L"])
    assert Ts == run_cfg.robot.Ts and L == run_cfg.robot.L
    assert np.allclose(rollout["t"], np.arange(N + 1) * Ts, atol=1e-12)
    # the evaluation covers the training reference: train_periods laps of the trajectory
    assert N == round(run_cfg.controller.train_periods * run_cfg.trajectory.period / Ts)


def test_rollout_replays_through_eq_4(rollout):
    robot = Unicycle(L=float(rollout["L"]), Ts=float(rollout["Ts"]))
    q = torch.as_tensor(rollout["q"])
    u = torch.as_tensor(rollout["u"])
    replay = robot.rollout(q[0], u)
    assert replay.shape == q.shape
    assert (replay - q).abs().max() < dtype_tol(q, 1e-9, 1e-5)


def test_rollout_starts_at_the_configured_pose(rollout, run_cfg):
    assert np.allclose(rollout["q"][0], list(run_cfg.trajectory.q0), atol=1e-12)
    assert np.allclose(rollout["q"][0], [0.75, -0.1, math.pi / 2], atol=1e-12)


def test_tracking_mse_recomputed_from_rollout(rollout, smoke_metrics):
    rel = dtype_tol(rollout["q"], 1e-10, 1e-5)  # NumPy sums in another order than torch
    e = rollout["q_ref"][1:] - rollout["q"][1:]
    sq = e[:, 0] ** 2 + e[:, 1] ** 2 + _wrap(e[:, 2]) ** 2
    assert sq.mean() == pytest.approx(smoke_metrics["tracking.mse"], rel=rel, abs=1e-14)
    d2 = e[:, 0] ** 2 + e[:, 1] ** 2
    assert np.sqrt(d2.mean()) == pytest.approx(smoke_metrics["tracking.position_rmse"], rel=rel)
    assert np.sqrt(d2).max() == pytest.approx(smoke_metrics["tracking.max_position_error"], rel=rel)
    assert np.sqrt((_wrap(e[:, 2]) ** 2).mean()) == pytest.approx(smoke_metrics["tracking.heading_rmse"], rel=rel)
    u = rollout["u"]
    assert (u ** 2).sum(-1).mean() == pytest.approx(smoke_metrics["tracking.control_effort"], rel=rel)
    du = np.diff(u, axis=0)
    assert (du ** 2).sum(-1).mean() == pytest.approx(smoke_metrics["tracking.control_smoothness"], rel=rel)


@pytest.mark.parametrize("name, kind", [("predictor.pt", "elman"), ("controller.pt", "mlp")])
def test_checkpoints_load_weights_only(smoke_run, run_cfg, name, kind):
    from mobile_nn.models.elman import FEATURES

    # [VR, VL] and the pose features (pose: x, y, theta; trig: x, y, cos, sin); the controller's 8
    n_inputs = 2 + FEATURES[run_cfg.predictor.features] if kind == "elman" else 8
    payload = torch.load(smoke_run / name, map_location="cpu", weights_only=True)
    assert isinstance(payload, dict)
    assert "state_dict" in payload and "metadata" in payload
    sd = payload["state_dict"]
    assert sd and all(isinstance(v, torch.Tensor) for v in sd.values())
    assert payload["metadata"]["kind"] == kind
    assert payload["metadata"]["n_inputs"] == n_inputs


def test_checkpoints_rebuild_the_models(smoke_run, rollout):
    """The saved controller, driven in closed loop again, reproduces the saved rollout."""
    from mobile_nn.checkpoint import load_checkpoint, load_into
    from mobile_nn import control  # (the fixture `rollout` is the saved one)
    from mobile_nn.models import MLPController, ModifiedElman
    from mobile_nn.scaling import Scaling
    from mobile_nn.trajectories import Lemniscate

    pp, cp = load_checkpoint(smoke_run / "predictor.pt"), load_checkpoint(smoke_run / "controller.pt")
    sc = Scaling(**cp["metadata"]["scaling"])
    ctrl = MLPController(sc, **{k: cp["metadata"][k] for k in ("hidden", "inputs", "feedforward", "L", "Ts")})
    load_into(ctrl, cp)
    pred = ModifiedElman(Scaling(**pp["metadata"]["scaling"]), hidden=pp["metadata"]["hidden"],
                         features=pp["metadata"]["features"])
    load_into(pred, pp)
    robot = Unicycle(L=float(rollout["L"]), Ts=float(rollout["Ts"]))
    N = rollout["u"].shape[0]
    dtype = torch.as_tensor(rollout["u"]).dtype  # replayed in the run's own dtype
    ref = Lemniscate().reference(N, robot.Ts, dtype=dtype)
    assert np.allclose(ref.q.numpy(), rollout["q_ref"], rtol=0, atol=dtype_tol(ref.q, 1e-12, 1e-6))
    tol = dtype_tol(rollout["u"], 1e-10, 1e-5)
    with torch.no_grad():
        ro = control.rollout(ctrl.to(dtype), robot, ref.q_ext, torch.as_tensor(rollout["q"][0]), ref.n_steps)
    assert np.allclose(ro.u.numpy(), rollout["u"], rtol=0, atol=tol)
    assert np.allclose(ro.q.numpy(), rollout["q"], rtol=0, atol=tol)


def test_figures(smoke_run):
    figs = sorted(p.name for p in (smoke_run / "figures").iterdir())
    assert figs == sorted(f"{n}.png" for n in FIGURES)
    for name in figs:
        assert (smoke_run / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tensorboard_events(smoke_run):
    from tensorboard.backend.event_processing import event_accumulator as ea

    files = sorted((smoke_run / "tb").glob("events.out.tfevents.*"))
    assert files, list((smoke_run / "tb").iterdir())
    tags, hparams, images, steps = set(), {}, {}, {}
    for f in files:
        acc = ea.EventAccumulator(str(f), size_guidance={ea.SCALARS: 0, ea.TENSORS: 0, ea.IMAGES: 1})
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
        for t in acc.Tags()["scalars"]:
            steps.setdefault(t, []).extend(e.step for e in acc.Scalars(t))
        hparams.update(acc.PluginTagToContent("hparams"))
        images.update({t: acc.Images(t)[-1] for t in acc.Tags()["images"]})
    # each figure is in TensorBoard as the very PNG saved beside the run
    for name in ("fig07_mse", "fig09_tracking"):
        png = (smoke_run / "figures" / f"{name}.png").read_bytes()
        assert images[f"figures/{name}"].encoded_image_string == png, name
    for prefix in ("predictor/", "controller/", "tracking/"):
        assert any(t.startswith(prefix) for t in tags), (prefix, sorted(tags))
    for t in ("predictor/series_parallel_mse", "controller/tracking_mse", "tracking/mse"):
        assert t in tags
    # each end-of-run number is one point (the HParams tab reads these very scalars)
    assert steps["tracking/mse"] == [0] and steps["predictor/validation_parallel_mse"] == [0], steps
    assert hparams, "no hparams plugin data"
    assert any(k.endswith("experiment") for k in hparams)
    assert any(k.endswith("session_start_info") for k in hparams)
    # the experiment summary names the metrics it tracks
    exp = b"".join(v for k, v in hparams.items() if k.endswith("experiment"))
    assert b"tracking/mse" in exp


def test_config_yaml(smoke_run, run_cfg):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    assert (smoke_run / "config.yaml").is_file()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        smoke = compose("config", overrides=["experiment=smoke"])
    assert run_cfg.seed == 0 and run_cfg.progress is False
    # the smoke overrides were applied and the saved config is the resolved composition
    for key in ("identification", "controller", "excitation", "predictor", "trajectory", "robot"):
        assert OmegaConf.to_container(run_cfg[key]) == OmegaConf.to_container(smoke[key], resolve=True), key


# ---------------------------------------------------------------- determinism
@pytest.fixture(scope="module")
def repeat_runs(tmp_path_factory):
    """A second seed-0 run and a seed-1 run, in parallel (two cores)."""
    base = tmp_path_factory.mktemp("repeat")
    dirs = {"same": base / "seed0", "other": base / "seed1"}
    seeds = {"same": "seed=0", "other": "seed=1"}
    procs = {k: subprocess.Popen(train_cmd(d, "experiment=smoke", seeds[k]), cwd=REPO, env=train_env(),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k, d in dirs.items()}
    out = {}
    for k, p in procs.items():
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-4000:]
        out[k] = json.loads((dirs[k] / "metrics.json").read_text())
    return out


def _numbers(m):
    return {k: v for k, v in m.items() if not k.startswith("timing_s.")}


def test_same_seed_gives_identical_metrics(smoke_metrics, repeat_runs):
    a, b = _numbers(smoke_metrics), _numbers(repeat_runs["same"])
    assert a.keys() == b.keys()
    assert a == b


def test_different_seed_gives_different_metrics(smoke_metrics, repeat_runs):
    a, b = _numbers(smoke_metrics), _numbers(repeat_runs["other"])
    assert b["seed"] == 1
    for k in ("predictor.series_parallel_mse", "predictor.parallel_mse", "tracking.mse", "controller.train_mse"):
        assert a[k] != b[k], k


def test_jacobian_metrics_zero_for_the_plant_itself_and_one_for_twice_it():
    import torch

    from mobile_nn.models.base import Predictor
    from mobile_nn.pipeline import jacobian_metrics
    from mobile_nn.robot import Unicycle
    from mobile_nn.trajectories import Lemniscate

    robot = Unicycle()

    class PlantModel(Predictor):  # the exact kinematics, scaled by `gain` in u
        def __init__(self, gain):
            super().__init__()
            self.gain = gain

        def initial_state(self, batch_shape):
            return ()

        def step(self, u, q_in, state):
            return robot.step(q_in, self.gain * u), ()

    ref = Lemniscate().reference(100, robot.Ts, lookahead=8)
    m = jacobian_metrics(PlantModel(1.0), robot, ref)
    assert m["predictor.jacobian_rel_error_max"] < 1e-12
    m = jacobian_metrics(PlantModel(2.0), robot, ref)
    assert abs(m["predictor.jacobian_rel_error_median"] - 1.0) < 1e-9
    assert abs(m["predictor.jacobian_rel_error_max"] - 1.0) < 1e-9
