"""Trajectory tracking with a differential-drive robot as a Gymnasium environment.

At sample k the agent sees

    obs = [ex, ey, etheta, v_r, omega_r]   (float32)

where (ex, ey, etheta) = :func:`~mobile_nn.robot.robot_frame_error` (q_r(k+1), q(k)) is the
error from the robot's pose q(k) to the *next* reference pose, rotated into the robot's
frame (etheta wrapped to [-pi, pi]), and (v_r, omega_r) are the reference's linear and
angular speeds over the chord q_r(k) -> q_r(k+1). The action is the wheel speeds
(VR, VL) in m/s, a Box [-v_max, v_max]^2 (actions outside are clipped). The robot moves one
forward-Euler sample (:class:`~mobile_nn.robot.Unicycle`) and the reward is

    r = -(dx^2 + dy^2 + wrap(dtheta)^2)     with (dx, dy, dtheta) = q_r(k+1) - q(k+1).

An episode lasts ``periods`` periods of the trajectory and ends by truncation; it never
terminates. The start pose is the trajectory's ``start_pose()`` plus Gaussian noise of
``scenario["noise_std"]`` drawn from the env's seeded generator.
"""
from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..policy import build_trajectory
from ..robot import Unicycle, robot_frame_error, wrap_angle

__all__ = ["UnicycleTrackingEnv", "UnicycleTrackingVecEnv", "OBSERVATION", "SCENARIO_KEYS", "parse_scenario"]

#: the observation vector, in order
OBSERVATION = ("ex", "ey", "etheta", "v_r", "omega_r")
#: keys a scenario mapping may hold
SCENARIO_KEYS = ("noise_std", "v_max")
DEFAULT_V_MAX = 2.0


def _positive(name, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return float(v)


def parse_scenario(scenario: dict | None) -> dict[str, Any]:
    """Check a scenario mapping: ``noise_std`` [sx, sy, stheta] (start-pose noise, m, m,
    rad) and/or ``v_max`` (wheel-speed bound, m/s); None is the nominal scenario."""
    if scenario is None:
        return {}
    if not isinstance(scenario, dict):
        raise ValueError(f"scenario must be None or a mapping, got {type(scenario).__name__}")
    unknown = sorted(set(scenario) - set(SCENARIO_KEYS))
    if unknown:
        raise ValueError(f"unknown scenario keys {unknown}; supported: {', '.join(SCENARIO_KEYS)}")
    out = {}
    if "noise_std" in scenario:
        std = scenario["noise_std"]
        try:
            vals = [float(v) for v in std]
        except (TypeError, ValueError):
            vals = []
        if len(vals) != 3 or not all(math.isfinite(v) and v >= 0 for v in vals):
            raise ValueError(f"scenario.noise_std must be three non-negative numbers [sx, sy, stheta], got {std!r}")
        out["noise_std"] = vals
    if "v_max" in scenario:
        out["v_max"] = _positive("scenario.v_max", scenario["v_max"])
    return out


class _Tracking:
    """What both envs share: the reference, the plant, observation and reward (torch, batched)."""

    def __init__(self, trajectory, scenario, Ts, L, periods, v_max, dtype=torch.float64):
        self.scenario = parse_scenario(scenario)
        self.trajectory = build_trajectory("lemniscate" if trajectory is None else trajectory)
        self.robot = Unicycle(L=float(L), Ts=float(Ts))
        self.v_max = self.scenario.get("v_max", _positive("v_max", v_max))
        periods = _positive("periods", periods)
        self.n_steps = max(1, int(round(periods * self.trajectory.period / self.robot.Ts)))
        self.ref = self.trajectory.reference(self.n_steps, self.robot.Ts, dtype=dtype)
        self.q0 = torch.tensor(self.trajectory.start_pose(), dtype=dtype)
        self.noise_std = np.asarray(self.scenario.get("noise_std", [0.0, 0.0, 0.0]), dtype=np.float64)
        self.dtype = dtype
        inf = np.inf
        self.observation_space = spaces.Box(low=np.array([-inf, -inf, -np.pi, -inf, -inf], dtype=np.float32),
                                            high=np.array([inf, inf, np.pi, inf, inf], dtype=np.float32),
                                            dtype=np.float32)
        self.action_space = spaces.Box(low=-self.v_max, high=self.v_max, shape=(2,), dtype=np.float32)

    def start(self, rng: np.random.Generator, n: int) -> torch.Tensor:
        noise = rng.normal(size=(n, 3)) * self.noise_std
        return self.q0 + torch.as_tensor(noise, dtype=self.dtype)

    def observation(self, q: torch.Tensor, k: torch.Tensor) -> np.ndarray:
        ref = self.ref
        e = robot_frame_error(ref.q_ext[k + 1], q)
        obs = torch.cat((e, ref.v[k, None], ref.omega[k, None]), dim=-1)
        return obs.numpy().astype(np.float32)

    def action(self, a, n: int) -> torch.Tensor:
        u = torch.as_tensor(np.asarray(a, dtype=np.float64) if not isinstance(a, torch.Tensor) else a,
                            dtype=self.dtype)
        if u.numel() != 2 * n:
            raise ValueError(f"action must hold {n} x 2 wheel speeds (VR, VL), got shape {tuple(u.shape)}")
        u = u.reshape(n, 2)
        if not bool(torch.isfinite(u).all()):
            raise ValueError(f"action must be finite, got {u.tolist()}")
        return u.clamp(-self.v_max, self.v_max)

    def reward(self, q: torch.Tensor, k: torch.Tensor) -> np.ndarray:
        d = self.ref.q_ext[k] - q
        sq = d[..., 0] ** 2 + d[..., 1] ** 2 + wrap_angle(d[..., 2]) ** 2
        return (-sq).numpy()

    def info(self, q: torch.Tensor, k: torch.Tensor) -> dict[str, np.ndarray]:
        return {"k": k.numpy().copy(), "t": k.numpy() * self.robot.Ts, "pose": q.numpy().copy(),
                "reference_pose": self.ref.q_ext[k].numpy().copy()}


class UnicycleTrackingEnv(gym.Env):
    """One robot tracking a reference trajectory (see the module docstring).

    Args:
        trajectory: a registry name (default ``lemniscate``), a config mapping
            (``{"_target_": ..., **params}`` or ``{"name": ..., **params}``) or a
            :class:`~mobile_nn.trajectories.Trajectory`.
        scenario: None or a mapping with ``noise_std`` [sx, sy, stheta] (start-pose noise)
            and/or ``v_max`` (overrides the argument).
        Ts, L: sample time (s) and wheel base (m) of the simulated robot.
        periods: episode length in periods of the trajectory (truncation).
        v_max: wheel-speed bound of the action space (m/s).

    Attributes (for classical controllers that want the state rather than the
    observation): ``pose`` (3,) tensor, ``k`` sample, ``reference`` the sampled
    :class:`~mobile_nn.trajectories.Reference`. ``info`` holds ``k``, ``t`` (s), ``pose``
    and ``reference_pose`` q_r(k).
    """

    metadata = {"render_modes": [], "render_fps": 10}

    def __init__(self, trajectory=None, scenario: dict | None = None, Ts: float = 0.1, L: float = 0.306,
                 periods: float = 1.0, v_max: float = DEFAULT_V_MAX, render_mode: str | None = None):
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (no rendering)")
        self._core = _Tracking(trajectory, scenario, Ts, L, periods, v_max)
        self.observation_space = self._core.observation_space
        self.action_space = self._core.action_space
        self.render_mode = None
        self._q: torch.Tensor | None = None
        self._k = torch.zeros(1, dtype=torch.long)

    # ------------------------------------------------------------------ state
    @property
    def pose(self) -> torch.Tensor:
        if self._q is None:
            raise RuntimeError("call reset() first")
        return self._q[0]

    @property
    def k(self) -> int:
        return int(self._k[0])

    @property
    def reference(self):
        return self._core.ref

    @property
    def trajectory(self):
        return self._core.trajectory

    @property
    def n_steps(self) -> int:
        return self._core.n_steps

    @property
    def Ts(self) -> float:
        return self._core.robot.Ts

    @property
    def L(self) -> float:
        return self._core.robot.L

    @property
    def v_max(self) -> float:
        return self._core.v_max

    def _info(self) -> dict:
        i = self._core.info(self._q, self._k)
        return {"k": int(i["k"][0]), "t": float(i["t"][0]), "pose": i["pose"][0],
                "reference_pose": i["reference_pose"][0]}

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._q = self._core.start(self.np_random, 1)
        self._k = torch.zeros(1, dtype=torch.long)
        return self._core.observation(self._q, self._k)[0], self._info()

    def step(self, action):
        if self._q is None:
            raise RuntimeError("call reset() before step()")
        if self.k >= self._core.n_steps:
            raise RuntimeError("the episode is over (truncated); call reset()")
        u = self._core.action(action, 1)
        self._q = self._core.robot.step(self._q, u)
        self._k = self._k + 1
        reward = float(self._core.reward(self._q, self._k)[0])
        truncated = self.k >= self._core.n_steps
        return self._core.observation(self._q, self._k)[0], reward, False, truncated, self._info()


class UnicycleTrackingVecEnv(VectorEnv):
    """``num_envs`` robots on the same reference, stepped together as one torch batch.

    Same arguments, observation, action and reward as :class:`UnicycleTrackingEnv`, with a
    leading batch axis: observations (N, 5) float32, actions (N, 2) (ndarray or tensor),
    rewards (N,), terminations/truncations (N,) bool. Each robot draws its own start noise.
    Autoreset is ``next-step`` (Gymnasium's default): the step after a robot's episode
    ended resets that robot, ignores its action and returns reward 0. ``pose`` (N, 3) and
    ``k`` (N,) expose the state as tensors; infos hold arrays ``k``, ``t``, ``pose``,
    ``reference_pose``.
    """

    metadata = {"render_modes": [], "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, trajectory=None, scenario: dict | None = None, Ts: float = 0.1,
                 L: float = 0.306, periods: float = 1.0, v_max: float = DEFAULT_V_MAX,
                 render_mode: str | None = None):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (no rendering)")
        self._core = _Tracking(trajectory, scenario, Ts, L, periods, v_max)
        self.num_envs = num_envs
        self.single_observation_space = self._core.observation_space
        self.single_action_space = self._core.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self._q: torch.Tensor | None = None
        self._k = torch.zeros(num_envs, dtype=torch.long)
        self._autoreset = np.zeros(num_envs, dtype=bool)

    @property
    def pose(self) -> torch.Tensor:
        if self._q is None:
            raise RuntimeError("call reset() first")
        return self._q

    @property
    def k(self) -> torch.Tensor:
        return self._k

    @property
    def reference(self):
        return self._core.ref

    @property
    def trajectory(self):
        return self._core.trajectory

    @property
    def n_steps(self) -> int:
        return self._core.n_steps

    @property
    def Ts(self) -> float:
        return self._core.robot.Ts

    @property
    def L(self) -> float:
        return self._core.robot.L

    @property
    def v_max(self) -> float:
        return self._core.v_max

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if isinstance(seed, (list, tuple)):
            seed = int(np.random.SeedSequence([int(s) for s in seed]).generate_state(1)[0])
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
        self._q = self._core.start(self.np_random, self.num_envs)
        self._k = torch.zeros(self.num_envs, dtype=torch.long)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        return self._core.observation(self._q, self._k), self._core.info(self._q, self._k)

    def step(self, actions):
        if self._q is None:
            raise RuntimeError("call reset() before step()")
        core, n = self._core, self.num_envs
        u = core.action(actions, n)
        q = core.robot.step(self._q, u)
        k = self._k + 1
        rewards = core.reward(q, torch.clamp(k, max=core.ref.q_ext.shape[0] - 1)).astype(np.float64)
        truncated = (k >= core.n_steps).numpy()
        again = self._autoreset
        if again.any():
            idx = torch.as_tensor(np.flatnonzero(again))
            q[idx] = core.start(self.np_random, len(idx))
            k[idx] = 0
            rewards[again] = 0.0
            truncated[again] = False
        self._q, self._k = q, k
        terminated = np.zeros(n, dtype=bool)
        self._autoreset = truncated | terminated
        return (core.observation(q, k), rewards, terminated, truncated.copy(), core.info(q, k))
