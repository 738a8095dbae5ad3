"""stable-baselines3 drives the Gymnasium env as it expects (the optional ``rl`` extra)."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

pytest.importorskip("gymnasium", reason="the env needs the gym extra: pip install 'mobile-nn[gym]'")
sb3 = pytest.importorskip("stable_baselines3", reason="SB3 is the optional rl extra: pip install 'mobile-nn[rl]'")

import mobile_nn.envs  # noqa: E402,F401  (registers the id)
from mobile_nn.envs import ENV_ID, UnicycleTrackingEnv  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402


def test_sb3_check_env_passes_and_normalized_actions_silence_its_advice():
    with warnings.catch_warnings(record=True) as raw:
        warnings.simplefilter("always")
        check_env(UnicycleTrackingEnv(), warn=True)
    with warnings.catch_warnings(record=True) as norm:
        warnings.simplefilter("always")
        check_env(UnicycleTrackingEnv(normalize_actions=True, scenario={"noise_std": [0.01, 0.01, 0.02]}), warn=True)

    def advice(ws):
        return [w for w in ws if "normalized Box action space" in str(w.message)]

    assert advice(raw)  # the [-v_max, v_max] default is what SB3 warns about...
    assert not advice(norm)  # ...and normalize_actions=True is what it asks for


def test_make_vec_env_defaults_ppo_learn_evaluate_and_render():
    venv = make_vec_env(ENV_ID, seed=0)  # SB3's defaults: one env, Monitor, render_mode="rgb_array"
    n_steps = UnicycleTrackingEnv().n_steps
    assert venv.render_mode == "rgb_array"
    # a short learn keeps the test at seconds; PPO's default 8192-step learn is measured in docs/gymnasium.md
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps == 256
    mean, std = evaluate_policy(model, venv, n_eval_episodes=2)
    assert math.isfinite(mean) and mean < 0 and std >= 0  # the reward is a negative squared error
    monitor = venv.envs[0]
    assert monitor.get_episode_lengths()[-2:] == [n_steps, n_steps]  # episodes end by the registered limit
    frame = venv.get_images()[0]
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    tiled = venv.render()
    assert tiled.shape == frame.shape  # one env: SB3's tile is the frame itself
    venv.close()
