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
from mobile_nn.envs import (ENV_ID, OBSERVATION, RENDER_MODES, UnicycleTrackingEnv,  # noqa: E402
                            UnicycleTrackingVecEnv)
from mobile_nn.envs import tracking as env_module  # noqa: E402
from mobile_nn.policy import load_policy  # noqa: E402
from mobile_nn.robot import Unicycle, robot_frame_error, wrap_angle  # noqa: E402
from mobile_nn.scenarios import Scenario  # noqa: E402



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
Q0 = [0.75, -0.1, math.pi / 2]  # the lemniscate's start pose
FULL = {"name": "full", "periods": 0.5, "q0_offset": [0.05, -0.05, 0.1], "noise_std": [0.02, 0.02, 0.05],
        "v_max": 0.8, "disturbance": {"kind": "random", "std": [0.05, 0.05]},
        "mismatch": {"L": 0.1, "right_wheel": 0.05, "left_wheel": -0.05},
        "dynamics": {"kind": "pd", "kd_v": 1.0, "kd_w": 0.5}, "seed": 3}


@pytest.mark.parametrize("scenario", [None, {"noise_std": [0.05, 0.05, 0.1]}, {"v_max": 1.0}, FULL,
                                      Scenario(noise_std=(0.01, 0.01, 0.02), mismatch={"L": 0.1}),
                                      {"disturbance": {"kind": "step", "value": [0.1, -0.1], "time": 2.0},
                                       "dynamics": {"kind": "first_order"}}])
def test_check_env_passes(scenario):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advisory warnings (unbounded Box, non-normalised actions)
        check_env(UnicycleTrackingEnv(scenario=scenario), skip_render_check=True)
        check_env(UnicycleTrackingEnv(scenario=scenario, start_noise=[0.1, 0.1, 0.2]), skip_render_check=True)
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


def test_actions_are_clipped_to_the_action_space():
    env = UnicycleTrackingEnv(v_max=0.5)
    assert env.v_max == 0.5 and float(env.action_space.high[1]) == 0.5
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([9.0, 9.0], dtype=np.float32))
    np.testing.assert_array_equal(info["command"], [0.5, 0.5])
    np.testing.assert_array_equal(info["applied"], [0.5, 0.5])
    q0 = torch.tensor(Q0, dtype=torch.float64)
    want = Unicycle().step(q0, torch.tensor([0.5, 0.5], dtype=torch.float64))
    np.testing.assert_allclose(info["pose"], want.numpy(), atol=1e-12)


def test_v_max_saturation_bounds_the_applied_wheel_speeds():
    env = UnicycleTrackingEnv(scenario={"v_max": 0.5})  # the driver saturates; the action space stays 2 m/s
    assert env.v_max == 2.0 and env.scenario.v_max == 0.5
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    q = torch.tensor(Q0, dtype=torch.float64)
    saturated = 0
    for _ in range(30):
        a = rng.uniform(-2, 2, 2).astype(np.float32)
        _, _, _, _, info = env.step(a)
        np.testing.assert_array_equal(info["command"], a.astype(np.float64))
        np.testing.assert_array_equal(info["applied"], np.clip(a.astype(np.float64), -0.5, 0.5))
        assert np.abs(info["applied"]).max() <= 0.5
        saturated += int(np.abs(info["command"]).max() > 0.5)
        q = Unicycle().step(q, torch.as_tensor(info["applied"]))
        np.testing.assert_allclose(info["pose"], q.numpy(), atol=1e-12)
    assert saturated > 10


def test_start_noise_is_seeded():
    env = UnicycleTrackingEnv(start_noise=[0.1, 0.1, 0.2])
    p1 = env.reset(seed=5)[1]["pose"]
    p2 = env.reset(seed=5)[1]["pose"]
    p3 = env.reset(seed=6)[1]["pose"]
    np.testing.assert_array_equal(p1, p2)
    assert not np.allclose(p1, p3)
    assert np.abs(p1 - np.array(Q0)).max() > 0
    nominal = UnicycleTrackingEnv().reset(seed=5)[1]["pose"]
    np.testing.assert_allclose(nominal, Q0)


def test_q0_offset_moves_the_start_pose():
    env = UnicycleTrackingEnv(scenario={"q0_offset": [0.1, -0.2, 0.3]})
    _, info = env.reset(seed=0)
    np.testing.assert_allclose(info["pose"], np.array(Q0) + [0.1, -0.2, 0.3], atol=1e-12)
    np.testing.assert_array_equal(info["measured_pose"], info["pose"])  # no measurement noise


def test_measurement_noise_changes_observations_not_the_true_trajectory():
    """Same seed and the same open-loop actions: with and without measurement noise the
    true poses and rewards agree, the observations do not; obs comes from the measured pose."""
    noisy = UnicycleTrackingEnv(scenario={"noise_std": [0.05, 0.05, 0.1]})
    clean = UnicycleTrackingEnv()
    on, i_n = noisy.reset(seed=4)
    oc, i_c = clean.reset(seed=4)
    np.testing.assert_array_equal(i_n["pose"], i_c["pose"])
    assert not np.allclose(on, oc)
    ref = noisy.reference
    rng = np.random.default_rng(2)
    for k in range(40):
        a = rng.uniform(-0.5, 1.0, 2).astype(np.float32)
        on, rn, _, _, i_n = noisy.step(a)
        oc, rc, _, _, i_c = clean.step(a)
        np.testing.assert_array_equal(i_n["pose"], i_c["pose"])
        assert rn == rc
        assert not np.allclose(on, oc) and not np.allclose(i_n["measured_pose"], i_n["pose"])
        np.testing.assert_array_equal(i_c["measured_pose"], i_c["pose"])
        qm = torch.as_tensor(i_n["measured_pose"])
        want = torch.cat((robot_frame_error(ref.q_ext[k + 2], qm), ref.v[k + 1:k + 2], ref.omega[k + 1:k + 2]))
        np.testing.assert_allclose(on, want.numpy(), rtol=1e-6, atol=1e-6)
    # seeded from reset(seed=...): the same seed repeats the noise, another one does not
    m1 = [noisy.reset(seed=9)[1]["measured_pose"], noisy.step(np.ones(2, np.float32))[4]["measured_pose"]]
    m2 = [noisy.reset(seed=9)[1]["measured_pose"], noisy.step(np.ones(2, np.float32))[4]["measured_pose"]]
    m3 = noisy.reset(seed=10)[1]["measured_pose"]
    np.testing.assert_array_equal(np.stack(m1), np.stack(m2))
    assert not np.allclose(m1[0], m3)


def test_mismatch_makes_the_true_plant_differ():
    env = UnicycleTrackingEnv(scenario={"mismatch": {"L": 0.1}})
    assert env.L == 0.306 and env.true_plant.L == pytest.approx(0.306 * 1.1)
    _, info = env.reset(seed=0)
    q = q_nom = torch.as_tensor(info["pose"])
    true, nominal = Unicycle(L=0.306 * 1.1), Unicycle(L=0.306)
    for _ in range(30):
        _, _, _, _, info = env.step(np.array([0.6, 0.2], dtype=np.float32))  # turning: L matters
        u = torch.as_tensor(info["applied"])
        q, q_nom = true.step(q, u), nominal.step(q_nom, u)
        np.testing.assert_allclose(info["pose"], q.numpy(), atol=1e-12)
    assert np.abs(info["pose"] - q_nom.numpy()).max() > 1e-2


def test_wheel_mismatch_and_disturbance_reach_the_applied_speeds():
    env = UnicycleTrackingEnv(scenario={"mismatch": {"right_wheel": 0.1, "left_wheel": -0.2},
                                        "disturbance": {"kind": "constant", "value": [0.1, -0.1]}})
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, 0.5], dtype=np.float32))
    np.testing.assert_allclose(info["applied"], [(0.5 + 0.1) * 1.1, (0.5 - 0.1) * 0.8], atol=1e-12)


def test_periods_from_the_scenario():
    assert UnicycleTrackingEnv(scenario={"periods": 0.5}).n_steps == 50
    assert UnicycleTrackingEnv(scenario={"noise_std": [0.0, 0.0, 0.0]}, periods=2).n_steps == 200
    assert UnicycleTrackingEnv(scenario=Scenario(periods=1.5)).n_steps == 150
    assert UnicycleTrackingEnv(scenario={"periods": 2}, periods=2.0).n_steps == 200
    with pytest.raises(ValueError, match="periods"):
        UnicycleTrackingEnv(scenario={"periods": 2}, periods=1)


def test_scenario_config_mapping_is_accepted():
    """conf/scenario/*.yaml as Hydra loads them (with _target_) build the env."""
    omegaconf = pytest.importorskip("omegaconf")
    OC = omegaconf.OmegaConf
    base = OC.load(REPO / "conf" / "scenario" / "default.yaml")
    for path in sorted((REPO / "conf" / "scenario").glob("*.yaml")):
        own = OC.load(path)
        own.pop("defaults", None)  # what Hydra's defaults list does: default.yaml, then this file
        cfg = OC.merge(base, own)
        env = UnicycleTrackingEnv(scenario=cfg)
        assert isinstance(env.scenario, Scenario), path.name
        env.reset(seed=0)
        obs, r, *_ = env.step(np.array([0.3, 0.3], dtype=np.float32))
        assert np.isfinite(obs).all() and math.isfinite(r), path.name


@pytest.mark.parametrize("kwargs, msg", [
    ({"scenario": {"wind": 3}}, "unknown scenario keys.*wind"),
    ({"scenario": {"noise_std": [0.1, 0.1]}}, "noise_std"),
    ({"scenario": {"noise_std": [0.1, -0.1, 0.0]}}, "noise_std"),
    ({"scenario": {"noise_std": 0.1}}, "noise_std"),
    ({"scenario": {"v_max": 0}}, "v_max"),
    ({"scenario": {"q0_offset": [0.0, 0.0]}}, "q0_offset"),
    ({"scenario": {"periods": -1}}, "periods"),
    ({"scenario": {"seed": "x"}}, "seed"),
    ({"scenario": {"disturbance": {"kind": "gust"}}}, "disturbance"),
    ({"scenario": {"disturbance": {"gust": 1.0}}}, "disturbance"),
    ({"scenario": {"disturbance": {"kind": "step", "time": "soon"}}}, "disturbance"),
    ({"scenario": {"disturbance": "random"}}, "disturbance"),
    ({"scenario": {"mismatch": {"L": -1.5}}}, "mismatch.L"),
    ({"scenario": {"dynamics": {"kind": "pd", "mass": 0}}}, "dynamics.mass"),
    ({"scenario": {"_target_": "somewhere.Else"}}, "_target_"),
    ({"scenario": "rainy"}, "mapping"),
    ({"start_noise": [0.1, 0.1]}, "start_noise"),
    ({"start_noise": [0.1, 0.1, -0.1]}, "start_noise"),
    ({"periods": 0}, "periods"),
    ({"trajectory": "no_such_curve"}, "unknown trajectory"),
    ({"render_mode": "rgb"}, "render_mode"),
    ({"render_mode": "ansi"}, "render_mode"),
    ({"normalize_actions": "yes"}, "normalize_actions"),
    ({"normalize_actions": 1}, "normalize_actions"),
    ({"normalize_actions": None}, "normalize_actions"),
])
def test_bad_arguments(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        UnicycleTrackingEnv(**kwargs)
    with pytest.raises(ValueError, match=msg):
        UnicycleTrackingVecEnv(num_envs=2, **kwargs)


def test_bad_render_mode_through_make_is_one_line():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's own "not in the possible render_modes"
        with pytest.raises(ValueError, match="render_mode 'rgb' is not supported") as e:
            gymnasium.make(ENV_ID, render_mode="rgb")
    assert "\n" not in str(e.value)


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

        def act(obs, info):  # a fair controller sees the measured pose only
            if info["k"] == 0:
                ctrl.reset(base.measured_pose, base.reference)
            return ctrl.act(base.k, base.measured_pose, base.reference).numpy().astype(np.float32)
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
    venv = UnicycleTrackingVecEnv(num_envs=2, periods=0.2, start_noise=[0.05, 0.05, 0.05])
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
    assert np.isnan(info["command"]).all() and np.isnan(info["applied"]).all()
    assert not np.allclose(info["pose"][0], info["pose"][1])  # each robot draws its own noise


def test_policy_step_batch_drives_vector_env(policy_run):
    pol = load_policy(policy_run)
    venv = UnicycleTrackingVecEnv(num_envs=4, trajectory=pol.trajectory, Ts=pol.Ts, L=pol.L,
                                  start_noise=[0.03, 0.03, 0.05])
    obs, info = venv.reset(seed=0)
    pol.reset(venv.pose)
    total = np.zeros(4)
    for _ in range(venv.n_steps):
        u = pol.step_batch(venv.pose, float(venv.k[0]) * venv.Ts)  # torch in, torch out
        obs, r, term, trunc, info = venv.step(u)
        total += r
    assert trunc.all()
    zero = UnicycleTrackingVecEnv(num_envs=4, trajectory=pol.trajectory, start_noise=[0.03, 0.03, 0.05])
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


@pytest.mark.parametrize("scenario", [None, FULL, {"periods": 0.3, "mismatch": {"L": 0.1, "left_wheel": 0.1},
                                                    "disturbance": {"kind": "step", "value": [0.1, -0.1],
                                                                    "time": 1.0}}])
def test_vector_env_equals_single_envs_for_the_same_seeds(scenario):
    """Robot i of reset(seed=s) is the single env of reset(seed=s + i): start, measurement
    and disturbance noise, dynamics state, and across the next-step autoreset."""
    n, s = 3, 11
    kw = dict(scenario=scenario, start_noise=[0.05, 0.05, 0.1], periods=None if scenario else 0.3)
    venv = UnicycleTrackingVecEnv(num_envs=n, **kw)
    singles = [UnicycleTrackingEnv(**kw) for _ in range(n)]
    obs, info = venv.reset(seed=s)
    outs = [e.reset(seed=s + i) for i, e in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack([o[0] for o in outs]))
    for key in ("pose", "measured_pose", "reference_pose"):
        np.testing.assert_array_equal(info[key], np.stack([o[1][key] for o in outs]))
    assert len({tuple(p) for p in info["pose"]}) == n  # each robot its own start noise
    rng = np.random.default_rng(1)
    done = np.zeros(n, dtype=bool)
    for _ in range(venv.n_steps + 5):  # through one autoreset
        a = rng.uniform(-1, 1.5, (n, 2)).astype(np.float32)
        obs, r, term, trunc, info = venv.step(a)
        for i, e in enumerate(singles):
            if done[i]:
                o, si = e.reset()  # the vector env's autoreset: no new seed
                assert r[i] == 0 and info["k"][i] == 0
            else:
                o, ri, _, _, si = e.step(a[i])
                assert r[i] == ri
                np.testing.assert_array_equal(info["command"][i], si["command"])
                np.testing.assert_array_equal(info["applied"][i], si["applied"])
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(info["pose"][i], si["pose"])
            np.testing.assert_array_equal(info["measured_pose"][i], si["measured_pose"])
        done = trunc | term
        assert r.shape == (n,) and term.dtype == bool and trunc.dtype == bool
    # a list of seeds seeds the robots one by one
    o_list, _ = venv.reset(seed=[s + 2, s, s + 1])
    np.testing.assert_array_equal(o_list[0], singles[0].reset(seed=s + 2)[0])
    np.testing.assert_array_equal(o_list[1], singles[0].reset(seed=s)[0])
    with pytest.raises(ValueError, match="seeds"):
        venv.reset(seed=[1, 2])


# ---------------------------------------------------------------- options RL libraries need
def _frame_ok(frame):
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and min(frame.shape[:2]) >= 100
    assert frame.std() > 0  # something was drawn


def test_render_rgb_array():
    env = UnicycleTrackingEnv(render_mode="rgb_array")
    assert env.metadata["render_modes"] == list(RENDER_MODES) and env.render_mode == "rgb_array"
    with pytest.raises(RuntimeError, match="reset"):
        env.render()
    env.reset(seed=0)
    first = env.render()
    _frame_ok(first)
    for _ in range(15):
        env.step(np.array([1.0, 0.6], dtype=np.float32))
    frame = env.render()
    _frame_ok(frame)
    assert frame.shape == first.shape and not np.array_equal(frame, first)  # the robot moved
    env.close()
    assert UnicycleTrackingEnv().render() is None  # no render_mode: nothing
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(UnicycleTrackingEnv(render_mode="rgb_array"), skip_render_check=False)
    made = gymnasium.make(ENV_ID, render_mode="rgb_array")
    made.reset(seed=0)
    assert made.render().shape == first.shape


def test_vector_env_renders_all_robots_in_one_frame():
    venv = gymnasium.make_vec(ENV_ID, num_envs=3, render_mode="rgb_array", start_noise=[0.1, 0.1, 0.2])
    assert venv.render_mode == "rgb_array" and "rgb_array" in venv.metadata["render_modes"]
    venv.reset(seed=0)
    for _ in range(venv.n_steps + 3):  # across the autoreset: the reset robots' trails restart
        venv.step(np.full((3, 2), 0.5, dtype=np.float32))
    frame = venv.render()
    _frame_ok(frame)
    single = UnicycleTrackingEnv(render_mode="rgb_array")
    single.reset(seed=0)
    assert frame.shape == single.render().shape
    assert [len(t) for t in venv.unwrapped._trails] == [3, 3, 3]
    venv.close()


def test_render_human_draws_in_a_window(monkeypatch):
    import matplotlib.pyplot as plt

    monkeypatch.setattr(env_module, "_window_pyplot", lambda: plt)  # Agg stands in for a GUI backend
    env = UnicycleTrackingEnv(render_mode="human", periods=0.05)
    env.reset(seed=0)
    assert env.render() is None
    env.step(np.array([0.5, 0.5], dtype=np.float32))  # human mode draws on every step
    fig = env._renderer.fig
    assert plt.fignum_exists(fig.number)
    np.testing.assert_allclose(env._renderer.trails[0].get_xydata()[-1], env.pose[:2].numpy())
    env.close()
    assert not plt.fignum_exists(fig.number)


def test_render_human_without_a_display_warns_and_does_not_crash(monkeypatch):
    monkeypatch.setattr(env_module, "_window_pyplot", lambda: None)
    env = UnicycleTrackingEnv(render_mode="human")
    with pytest.warns(UserWarning, match="rgb_array"):
        env.reset(seed=0)
    _, r, *_ = env.step(np.array([0.5, 0.5], dtype=np.float32))
    assert env.render() is None and math.isfinite(r)
    env.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="headless detection is X11/Wayland's")
def test_no_window_backend_without_a_display(monkeypatch):
    import matplotlib

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    before = matplotlib.get_backend()
    if before.lower() != "agg":
        pytest.skip(f"pyplot already runs on {before}")
    assert env_module._window_pyplot() is None
    assert matplotlib.get_backend() == before


@pytest.mark.parametrize("v_max", [2.0, 1.5])
def test_normalized_actions_give_the_same_wheel_speeds(v_max):
    sc = {"v_max": 1.2, "mismatch": {"L": 0.05}}  # saturation after the scaling
    raw = UnicycleTrackingEnv(v_max=v_max, scenario=sc)
    norm = UnicycleTrackingEnv(v_max=v_max, scenario=sc, normalize_actions=True)
    assert float(raw.action_space.high[0]) == v_max
    np.testing.assert_array_equal(norm.action_space.low, [-1, -1])
    np.testing.assert_array_equal(norm.action_space.high, [1, 1])
    raw.reset(seed=0)
    norm.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = (rng.integers(-10, 11, 2) / 8).astype(np.float32)  # multiples of 1/8: a * v_max is exact
        _, r1, _, _, i1 = raw.step(a * np.float32(v_max))
        _, r2, _, _, i2 = norm.step(a)
        for key in ("command", "applied", "pose"):
            np.testing.assert_array_equal(i1[key], i2[key], err_msg=key)
        assert r1 == r2
    np.testing.assert_array_equal(norm.step(np.array([3.0, -3.0], np.float32))[4]["command"], [v_max, -v_max])
    venv = UnicycleTrackingVecEnv(num_envs=2, v_max=v_max, normalize_actions=True)
    np.testing.assert_array_equal(venv.single_action_space.high, [1, 1])
    venv.reset(seed=0)
    raw.reset(seed=0)
    a = np.array([[0.5, -0.25], [1.0, 0.75]], dtype=np.float32)
    info = venv.step(a)[4]
    np.testing.assert_array_equal(info["command"][0], raw.step(a[0] * np.float32(v_max))[4]["command"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(norm, skip_render_check=True)


def test_max_episode_steps_is_registered():
    default = UnicycleTrackingEnv()
    env = gymnasium.make(ENV_ID)
    assert env.spec.max_episode_steps == default.n_steps == gymnasium.spec(ENV_ID).max_episode_steps
    total, n = episode(env, zero_action)
    assert n == default.n_steps
    assert gymnasium.make_vec(ENV_ID, num_envs=2).n_steps == default.n_steps


def test_max_episode_steps_caps_longer_episodes_alike_in_make_and_make_vec():
    """The registered limit is gymnasium.make's TimeLimit: a longer episode needs it raised."""
    long = UnicycleTrackingEnv(periods=2).n_steps
    limit = gymnasium.spec(ENV_ID).max_episode_steps
    assert long > limit
    assert episode(gymnasium.make(ENV_ID, periods=2), zero_action)[1] == limit
    assert gymnasium.make_vec(ENV_ID, num_envs=2, periods=2).n_steps == limit
    assert episode(gymnasium.make(ENV_ID, periods=2, max_episode_steps=long), zero_action)[1] == long
    assert gymnasium.make_vec(ENV_ID, num_envs=2, periods=2, max_episode_steps=long).n_steps == long
    assert gymnasium.make_vec(ENV_ID, num_envs=2, periods=2, max_episode_steps=-1).n_steps == long
    assert UnicycleTrackingVecEnv(num_envs=2, periods=2).n_steps == long  # constructed directly: no limit
    for bad in (0, 1.5, True, "100"):
        with pytest.raises(ValueError, match="max_episode_steps"):
            UnicycleTrackingVecEnv(num_envs=2, max_episode_steps=bad)
