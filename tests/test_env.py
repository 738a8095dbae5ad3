"""mobile_nn.envs: the Gymnasium tracking environment and its batched version."""
from __future__ import annotations

import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

gymnasium = pytest.importorskip("gymnasium")

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import mobile_nn.envs  # noqa: E402,F401  (registers the id)
from gymnasium.utils.env_checker import check_env  # noqa: E402
from mobile_nn.envs import ENV_ID, OBSERVATION, UnicycleTrackingEnv, UnicycleTrackingVecEnv  # noqa: E402
from mobile_nn.policy import load_policy  # noqa: E402
from mobile_nn.robot import Unicycle, robot_frame_error, wrap_angle  # noqa: E402

POLICY_RUN_OVERRIDES = ("experiment=smoke", "figures=false", "controller.epochs=60", "controller.train_periods=1")


def trained_run(tmp_path_factory) -> Path:
    """Same run directory as tests/test_policy.py (trained once per session)."""
    run_dir = tmp_path_factory.getbasetemp() / "mobile_nn_policy_run"
    if not (run_dir / "metrics.json").is_file():
        env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
        proc = subprocess.run([sys.executable, str(REPO / "scripts" / "train.py"), *POLICY_RUN_OVERRIDES,
                               f"hydra.run.dir={run_dir}", "progress=false"],
                              cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"training failed ({proc.returncode}):\n{proc.stderr[-4000:]}"
    return run_dir


@pytest.fixture(scope="session")
def policy_run(tmp_path_factory) -> Path:
    return trained_run(tmp_path_factory)


def episode(env, act, seed=0) -> tuple[float, int]:
    obs, info = env.reset(seed=seed)
    total, n = 0.0, 0
    while True:
        obs, r, terminated, truncated, info = env.step(act(obs, info))
        total += r
        n += 1
        if terminated or truncated:
            return total, n


def zero_action(obs, info):
    return np.zeros(2, dtype=np.float32)


def _kanayama_inline(L, Ts, K_x=2.0, K_y=8.0, K_theta=4.0):
    """Kanayama's law on the observation: the error to q_r(k+1) less one sample of the
    reference's own motion approximates the error to q_r(k) the law is written for."""
    def act(obs, info):
        ex, ey, eth, v_r, w_r = (float(v) for v in obs)
        ex, eth = ex - v_r * Ts, eth - w_r * Ts
        v = v_r * math.cos(eth) + K_x * ex
        w = w_r + v_r * (K_y * ey + K_theta * math.sin(eth))
        return np.array([v + 0.5 * L * w, v - 0.5 * L * w], dtype=np.float32)
    return act


# ---------------------------------------------------------------- API conformance
@pytest.mark.parametrize("scenario", [None, {"noise_std": [0.05, 0.05, 0.1]}, {"v_max": 1.0}])
def test_check_env_passes(scenario):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advisory warnings (unbounded Box, non-normalised actions)
        check_env(UnicycleTrackingEnv(scenario=scenario), skip_render_check=True)
        env = gymnasium.make(ENV_ID, scenario=scenario)
        check_env(env.unwrapped, skip_render_check=True)
        episode(env, lambda o, i: env.action_space.sample())


def test_registered_on_import():
    env = gymnasium.make(ENV_ID, trajectory="lemniscate", scenario=None)
    assert isinstance(env.unwrapped, UnicycleTrackingEnv)
    assert env.observation_space.shape == (len(OBSERVATION),) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (2,) and float(env.action_space.high[0]) == pytest.approx(2.0)


def test_observation_reward_and_truncation():
    env = UnicycleTrackingEnv(periods=2.0)
    obs, info = env.reset(seed=0)
    ref = env.reference
    q0 = torch.tensor([0.75, -0.1, math.pi / 2], dtype=torch.float64)
    np.testing.assert_allclose(info["pose"], q0.numpy())
    want = torch.cat((robot_frame_error(ref.q_ext[1], q0), ref.v[:1], ref.omega[:1])).numpy()
    assert obs.dtype == np.float32 and obs.shape == (5,)
    np.testing.assert_allclose(obs, want, rtol=1e-6, atol=1e-6)
    a = np.array([0.25, 0.5], dtype=np.float32)  # exact in float32
    obs, r, term, trunc, info = env.step(a)
    q1 = Unicycle().step(q0, torch.tensor([0.25, 0.5], dtype=torch.float64))
    d = ref.q_ext[1] - q1
    assert r == pytest.approx(-float(d[0] ** 2 + d[1] ** 2 + wrap_angle(d[2]) ** 2), rel=1e-12)
    assert info["k"] == 1 and info["t"] == pytest.approx(0.1) and not term and not trunc
    total, n = 1, 1
    while not trunc:
        obs, r, term, trunc, info = env.step(a)
        n += 1
        assert not term
    assert n == env.n_steps == 200  # two periods of 10 s at Ts = 0.1
    with pytest.raises(RuntimeError, match="reset"):
        env.step(a)


def test_actions_are_clipped_to_v_max():
    env = UnicycleTrackingEnv(scenario={"v_max": 0.5})
    assert env.v_max == 0.5 and float(env.action_space.high[1]) == 0.5
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([9.0, 9.0], dtype=np.float32))
    q0 = torch.tensor([0.75, -0.1, math.pi / 2], dtype=torch.float64)
    want = Unicycle().step(q0, torch.tensor([0.5, 0.5], dtype=torch.float64))
    np.testing.assert_allclose(info["pose"], want.numpy(), atol=1e-12)


def test_start_noise_is_seeded():
    env = UnicycleTrackingEnv(scenario={"noise_std": [0.1, 0.1, 0.2]})
    p1 = env.reset(seed=5)[1]["pose"]
    p2 = env.reset(seed=5)[1]["pose"]
    p3 = env.reset(seed=6)[1]["pose"]
    np.testing.assert_array_equal(p1, p2)
    assert not np.allclose(p1, p3)
    assert np.abs(p1 - np.array([0.75, -0.1, math.pi / 2])).max() > 0
    nominal = UnicycleTrackingEnv().reset(seed=5)[1]["pose"]
    np.testing.assert_allclose(nominal, [0.75, -0.1, math.pi / 2])


@pytest.mark.parametrize("kwargs, msg", [
    ({"scenario": {"wind": 3}}, "unknown scenario keys"),
    ({"scenario": {"noise_std": [0.1, 0.1]}}, "noise_std"),
    ({"scenario": {"noise_std": [0.1, -0.1, 0.0]}}, "noise_std"),
    ({"scenario": {"v_max": 0}}, "v_max"),
    ({"scenario": "rainy"}, "mapping"),
    ({"periods": 0}, "periods"),
    ({"trajectory": "no_such_curve"}, "unknown trajectory"),
    ({"render_mode": "human"}, "render_mode"),
])
def test_bad_arguments(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        UnicycleTrackingEnv(**kwargs)


def test_other_trajectory_by_name_and_mapping():
    env = gymnasium.make(ENV_ID, trajectory={"name": "lemniscate", "period": 20.0}, periods=1.5)
    env.reset(seed=0)
    assert env.unwrapped.n_steps == 300


# ---------------------------------------------------------------- controllers drive it
def test_trained_controller_beats_zero_action(policy_run):
    pol = load_policy(policy_run)
    env = gymnasium.make(ENV_ID, trajectory=pol.trajectory, Ts=pol.Ts, L=pol.L)

    def neural(obs, info):
        if info["k"] == 0:
            pol.reset(info["pose"])
        return np.asarray(pol.step(info["pose"], info["t"]), dtype=np.float32)

    zero, n0 = episode(env, zero_action)
    ours, n1 = episode(env, neural)
    assert n0 == n1 == 100
    assert ours > 0.1 * zero, f"neural {ours:.3f} vs zero action {zero:.3f}"  # both negative


def test_kanayama_drives_it():
    env = gymnasium.make(ENV_ID, scenario={"noise_std": [0.05, 0.05, 0.1]})
    base = env.unwrapped
    try:
        from mobile_nn.baselines import Kanayama
    except ImportError:
        Kanayama = None
    if Kanayama is not None:
        ctrl = Kanayama(L=base.L, v_max=base.v_max)

        def act(obs, info):
            if info["k"] == 0:
                ctrl.reset(base.pose, base.reference)
            return ctrl.act(base.k, base.pose, base.reference).numpy().astype(np.float32)
    else:
        act = _kanayama_inline(base.L, base.Ts)
    zero, _ = episode(env, zero_action, seed=3)
    ours, _ = episode(env, act, seed=3)
    assert ours > 0.01 * zero, f"Kanayama {ours:.3f} vs zero action {zero:.3f}"
    inline, _ = episode(env, _kanayama_inline(base.L, base.Ts), seed=3)
    assert inline > 0.01 * zero


# ---------------------------------------------------------------- batched
def test_vector_env_matches_single_envs():
    n = 3
    venv = gymnasium.make_vec(ENV_ID, num_envs=n)
    assert isinstance(venv, UnicycleTrackingVecEnv)
    assert venv.observation_space.shape == (n, 5) and venv.action_space.shape == (n, 2)
    singles = [UnicycleTrackingEnv() for _ in range(n)]
    obs, info = venv.reset(seed=0)
    assert obs.shape == (n, 5) and obs.dtype == np.float32 and info["pose"].shape == (n, 3)
    s_obs = [e.reset(seed=0)[0] for e in singles]
    np.testing.assert_allclose(obs, np.stack(s_obs), atol=1e-7)
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.uniform(-1, 1.5, (n, 2)).astype(np.float32)
        obs, r, term, trunc, info = venv.step(a)
        outs = [e.step(a[i]) for i, e in enumerate(singles)]
        np.testing.assert_allclose(obs, np.stack([o[0] for o in outs]), atol=1e-6)
        np.testing.assert_allclose(r, [o[1] for o in outs], rtol=1e-12, atol=1e-15)
        assert r.shape == (n,) and term.dtype == bool and trunc.dtype == bool


def test_vector_env_autoresets_next_step():
    venv = UnicycleTrackingVecEnv(num_envs=2, periods=0.2, scenario={"noise_std": [0.05, 0.05, 0.05]})
    from gymnasium.vector import AutoresetMode

    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    venv.reset(seed=2)
    a = np.zeros((2, 2), dtype=np.float32)
    for k in range(venv.n_steps - 1):
        _, _, _, trunc, _ = venv.step(a)
        assert not trunc.any()
    _, _, _, trunc, info = venv.step(a)
    assert trunc.all() and (info["k"] == venv.n_steps).all()
    obs, r, term, trunc, info = venv.step(a)  # the reset step: action ignored, reward 0
    assert (info["k"] == 0).all() and (r == 0).all() and not trunc.any() and not term.any()
    assert not np.allclose(info["pose"][0], info["pose"][1])  # each robot draws its own noise


def test_policy_step_batch_drives_vector_env(policy_run):
    pol = load_policy(policy_run)
    venv = UnicycleTrackingVecEnv(num_envs=4, trajectory=pol.trajectory, Ts=pol.Ts, L=pol.L,
                                  scenario={"noise_std": [0.03, 0.03, 0.05]})
    obs, info = venv.reset(seed=0)
    pol.reset(venv.pose)
    total = np.zeros(4)
    for _ in range(venv.n_steps):
        u = pol.step_batch(venv.pose, float(venv.k[0]) * venv.Ts)  # torch in, torch out
        obs, r, term, trunc, info = venv.step(u)
        total += r
    assert trunc.all()
    zero = UnicycleTrackingVecEnv(num_envs=4, trajectory=pol.trajectory, scenario={"noise_std": [0.03, 0.03, 0.05]})
    zero.reset(seed=0)
    ztotal = sum(zero.step(np.zeros((4, 2)))[1] for _ in range(zero.n_steps))
    assert (total > 0.1 * ztotal).all(), (total, ztotal)


def test_every_registered_trajectory_runs():
    from mobile_nn.trajectories import names

    for name in names():
        if name == "mixed":  # a training-time draw of several trajectories
            continue
        env = UnicycleTrackingEnv(trajectory=name)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs), name
        for _ in range(5):
            obs, r, term, trunc, info = env.step(np.array([0.2, 0.3], dtype=np.float32))
            assert np.isfinite(obs).all() and math.isfinite(r), name
