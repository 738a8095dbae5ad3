"""Trajectory tracking with a differential-drive robot as a Gymnasium environment.

The env runs the project's evaluation conditions, a :class:`~mobile_nn.scenarios.Scenario`,
in the order of :func:`mobile_nn.evaluation.run_episode`. At sample k:

  measured pose   q_meas(k) = Actuation.measure(q(k))        (scenario.noise_std)
  observation     obs = [ex, ey, etheta, v_r, omega_r]       from q_meas(k)  (float32)
  command         u_cmd = action clipped to [-v_max, v_max]^2 (normalize_actions: [-1, 1]^2, x v_max)
  applied speeds  u = Actuation.apply(k, u_cmd)   (scenario.v_max, disturbance, wheel scales, dynamics)
  true plant      q(k+1) = forward-Euler step of eq. 4 with L * (1 + scenario.mismatch.L)
  reward          r = -(dx^2 + dy^2 + wrap(dtheta)^2),  (dx, dy, dtheta) = q_r(k+1) - q(k+1)

where (ex, ey, etheta) = :func:`~mobile_nn.robot.robot_frame_error` (q_r(k+1), q_meas(k)) is the error to the *next*
reference pose in the measured robot frame (etheta wrapped) and (v_r, omega_r) the reference's speeds over the chord
q_r(k) -> q_r(k+1); the reward uses the TRUE pose. An episode lasts ``scenario.periods`` periods and ends by truncation
(it never terminates). ``reset(seed=...)`` seeds the start-pose noise, the measurement noise and the random disturbance
(``scenario.seed`` is not used): equal seeds, equal episodes."""
from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..checks import is_list, number
from ..identification import pose_sq_error
from ..plotting import new_figure
from ..policy import build_trajectory
from ..robot import Unicycle, robot_frame_error
from ..scenarios import Scenario

__all__ = ["UnicycleTrackingEnv", "UnicycleTrackingVecEnv", "OBSERVATION", "SCENARIO_KEYS", "parse_scenario"]

#: the observation vector, in order
OBSERVATION = ("ex", "ey", "etheta", "v_r", "omega_r")
#: keys a scenario mapping may hold: Scenario's fields (= conf/scenario/default.yaml without ``_target_``)
SCENARIO_KEYS = tuple(f.name for f in dataclasses.fields(Scenario))
SCENARIO_TARGET = "mobile_nn.scenarios.Scenario"
DEFAULT_V_MAX = 2.0
#: episode length of the defaults (one 10 s lemniscate period at Ts = 0.1 s), the spec's ``max_episode_steps``
DEFAULT_STEPS = 100
RENDER_MODES = ("rgb_array", "human")
_SEED_HIGH = 2 ** 62
#: matplotlib's own fallback order for a backend that opens windows
_GUI_BACKENDS = ("macosx", "qtagg", "gtk4agg", "gtk3agg", "tkagg", "wxagg")


def _plain(v):
    """Mappings (e.g. an OmegaConf DictConfig) -> dicts, sequences -> lists, recursively."""
    if isinstance(v, Mapping):
        return {k: _plain(x) for k, x in v.items()}
    if is_list(v):
        return [_plain(x) for x in v]
    return v


def parse_scenario(scenario) -> Scenario | None:
    """None, a :class:`~mobile_nn.scenarios.Scenario`, or a mapping of its fields (nested ones
    for disturbance, mismatch and dynamics). Unknown keys and bad values raise ``ValueError``
    naming the key; a ``_target_`` key must name the Scenario class."""
    if scenario is None or isinstance(scenario, Scenario):
        return scenario
    if not isinstance(scenario, Mapping):
        raise ValueError(f"scenario must be None, a Scenario or a mapping, got {type(scenario).__name__}")
    d = _plain(scenario)
    target = d.pop("_target_", SCENARIO_TARGET)
    if target != SCENARIO_TARGET:
        raise ValueError(f"scenario._target_ must be {SCENARIO_TARGET!r}, got {target!r}")
    unknown = sorted(map(str, set(d) - set(SCENARIO_KEYS)))
    if unknown:
        raise ValueError(f"unknown scenario keys {unknown}; supported: {', '.join(SCENARIO_KEYS)}")
    return Scenario(**d)


def _window_pyplot():
    """pyplot on a backend that can open a window, or None where none can (headless)."""
    import matplotlib
    import matplotlib.pyplot as plt
    from matplotlib.backends import BackendFilter, backend_registry

    if matplotlib.get_backend().lower() not in backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE):
        return plt
    for name in _GUI_BACKENDS:
        try:
            plt.switch_backend(name)
            return plt
        except ImportError:  # not installed, or no display to open it on
            continue
    return None


class _Renderer:
    """Matplotlib frames of the reference path, the robots' true trails and their bodies."""

    def __init__(self, mode: str, core: "_Tracking", n: int, fps: float):
        from matplotlib.patches import Polygon  # matplotlib only when rendering

        self.mode, self.fps, self.Ts, self.plt, self.fig = mode, fps, core.robot.Ts, None, None
        self.ref = core.ref.q_ext[:, :2].numpy()
        self.body = core.robot.L * np.array([[0.5, 0.0], [-0.3, 0.25], [-0.3, -0.25]])  # nose along the heading
        if mode == "human":
            self.plt = _window_pyplot()
            if self.plt is None:
                warnings.warn("render_mode='human': no matplotlib backend can open a window here (no display?); "
                              "nothing will be shown. Use render_mode='rgb_array' for frames.", stacklevel=3)
                return
            self.fig = self.plt.figure("mobile_nn tracking", figsize=(5, 5))
            self.ax = self.fig.add_subplot()
        else:  # off-screen Agg canvas, whatever pyplot's backend is
            self.fig, self.ax = new_figure(figsize=(4, 4), dpi=100)
        ax = self.ax
        ax.plot(*self.ref.T, "k--", lw=1)
        self.target, = ax.plot([], [], "kx")  # q_r(k)
        self.trails = [ax.plot([], [], lw=1.5)[0] for _ in range(n)]
        self.bodies = [ax.add_patch(Polygon(self.body, color=t.get_color(), alpha=0.7)) for t in self.trails]
        ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)", title="k")  # tight_layout leaves room for it
        self.fig.tight_layout()

    def draw(self, trails: list[np.ndarray], k) -> np.ndarray | None:
        """Draw robot i's poses ``trails[i]`` (n_i, 3) up to sample ``k`` (one per robot)."""
        if self.fig is None:
            return None
        k = np.atleast_1d(np.asarray(k))
        self.target.set_data(self.ref[k, 0], self.ref[k, 1])
        for line, patch, q in zip(self.trails, self.bodies, trails):
            line.set_data(q[:, 0], q[:, 1])
            c, s_ = math.cos(q[-1, 2]), math.sin(q[-1, 2])
            patch.set_xy(self.body @ np.array([[c, s_], [-s_, c]]) + q[-1, :2])
        pts = np.concatenate([self.ref] + [q[:, :2] for q in trails])
        lo, hi = pts.min(0) - 0.3, pts.max(0) + 0.3  # the path's box, grown to keep a robot that drives off
        self.ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), title=f"k = {k[0]}, t = {k[0] * self.Ts:.1f} s")
        if self.mode == "human":
            self.fig.canvas.draw_idle()
            self.plt.pause(1.0 / self.fps)
            return None
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        if self.plt is not None and self.fig is not None:
            self.plt.close(self.fig)
        self.fig = None


class _Tracking:
    """What both envs share: the reference, the plants, observation and reward (torch, batched).
    Each robot's :class:`~mobile_nn.scenarios.Actuation` is rebuilt on its reset from its own
    generator: a robot of the vector env resets alone, and is the single env's episode for its seed."""

    def __init__(self, trajectory, scenario, Ts, L, periods, v_max, start_noise, normalize_actions=False,
                 max_episode_steps=None, dtype=torch.float64):
        has_periods = isinstance(scenario, Scenario) or (isinstance(scenario, Mapping) and "periods" in scenario)
        self.scenario = parse_scenario(scenario) or Scenario()
        if periods is not None:
            periods = number("periods", periods, 0, strict=True)
        if not has_periods:  # no scenario, or a mapping without `periods`: the argument (or 1) sets it
            self.scenario = dataclasses.replace(self.scenario, periods=1.0 if periods is None else periods)
        elif periods is not None and periods != float(self.scenario.periods):
            raise ValueError(f"periods={periods!r} conflicts with scenario.periods={self.scenario.periods!r}; "
                             "give the episode length in one place")
        self.trajectory = build_trajectory("lemniscate" if trajectory is None else trajectory)
        self.robot = Unicycle(L=float(L), Ts=float(Ts))  # nominal: what a controller is told
        self.true_plant = self.scenario.true_plant(self.robot)
        self.v_max = number("v_max", v_max, 0, strict=True)
        try:
            noise = [float(a) for a in ((0.0, 0.0, 0.0) if start_noise is None else start_noise)]
        except (TypeError, ValueError):
            noise = []
        if len(noise) != 3 or not all(math.isfinite(a) and a >= 0 for a in noise):
            raise ValueError(f"start_noise must be three non-negative numbers [sx, sy, stheta], got {start_noise!r}")
        self.start_noise = np.asarray(noise, dtype=np.float64)
        self.n_steps = max(1, int(round(float(self.scenario.periods) * self.trajectory.period / self.robot.Ts)))
        if max_episode_steps is not None and max_episode_steps != -1:  # -1: no limit, as gymnasium.make
            if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int) or max_episode_steps < 1:
                raise ValueError(f"max_episode_steps must be a positive integer, -1 or None, got {max_episode_steps!r}")
            self.n_steps = min(self.n_steps, max_episode_steps)
        self.ref = self.trajectory.reference(self.n_steps, self.robot.Ts, dtype=dtype)
        self.q0 = (torch.tensor(self.trajectory.start_pose(), dtype=dtype)
                   + torch.tensor(list(self.scenario.q0_offset), dtype=dtype))
        self.dtype = dtype
        sc = self.scenario
        # no measurement noise, no random disturbance, no velocity-loop state: one shared
        # Actuation serves every robot (rows are independent), the fast path for batches
        self.stateless = (not any(float(s) > 0 for s in sc.noise_std) and sc.disturbance.kind != "random"
                          and sc.dynamics.kind == "none")
        self.shared = sc.actuation(self.robot, (), dtype) if self.stateless else None
        high = np.array([np.inf, np.inf, np.pi, np.inf, np.inf], dtype=np.float32)
        self.observation_space = spaces.Box(low=-high, high=high, dtype=np.float32)
        self.bound = 1.0 if normalize_actions else self.v_max
        self.action_space = spaces.Box(low=-self.bound, high=self.bound, shape=(2,), dtype=np.float32)

    def start(self, rng: np.random.Generator):
        """One robot's start: (true pose (3,), its Actuation, measured pose (3,))."""
        noise = rng.normal(size=3) * self.start_noise
        seed = int(rng.integers(0, _SEED_HIGH))  # drawn on the fast path too: same streams
        act = (self.shared if self.stateless
               else dataclasses.replace(self.scenario, seed=seed).actuation(self.robot, (1,), self.dtype))
        q = self.q0 + torch.as_tensor(noise, dtype=self.dtype)
        return q, act, act.measure(q[None])[0]

    def advance(self, acts, q: torch.Tensor, k: torch.Tensor, u_cmd: torch.Tensor):
        """Commands through the Actuations, then the true plant: (applied u (N, 2), q(k+1), measured q(k+1)), N rows."""
        if self.stateless:
            u = u_cmd.clone()
            for kv in torch.unique(k).tolist():  # a step disturbance depends on k
                u[k == kv] = self.shared.apply(int(kv), u_cmd[k == kv])
            q_next = self.true_plant.step(q, u)
            return u, q_next, self.shared.measure(q_next)
        u = torch.cat([a.apply(int(k[i]), u_cmd[i:i + 1]) for i, a in enumerate(acts)])
        q_next = self.true_plant.step(q, u)
        return u, q_next, torch.cat([a.measure(q_next[i:i + 1]) for i, a in enumerate(acts)])

    def observation(self, q_meas: torch.Tensor, k: torch.Tensor) -> np.ndarray:
        ref = self.ref
        obs = torch.cat((robot_frame_error(ref.q_ext[k + 1], q_meas), ref.v[k, None], ref.omega[k, None]), dim=-1)
        return obs.detach().numpy().astype(np.float32)

    def action(self, a, n: int) -> torch.Tensor:
        u = torch.as_tensor(np.asarray(a, dtype=np.float64) if not isinstance(a, torch.Tensor) else a, dtype=self.dtype)
        if u.numel() != 2 * n:
            raise ValueError(f"action must hold {n} x 2 wheel speeds (VR, VL), got shape {tuple(u.shape)}")
        u = u.reshape(n, 2)
        if not bool(torch.isfinite(u).all()):
            raise ValueError(f"action must be finite, got {u.tolist()}")
        return u.clamp(-self.bound, self.bound) * (self.v_max / self.bound)

    def reward(self, q: torch.Tensor, k: torch.Tensor) -> np.ndarray:
        return (-pose_sq_error(self.ref.q_ext[k], q)).numpy()

    def info(self, q, q_meas, k, u_cmd=None, u=None) -> dict[str, np.ndarray]:
        out = {"k": k.numpy().copy(), "t": k.numpy() * self.robot.Ts, "pose": q.numpy().copy(),
               "measured_pose": q_meas.numpy().copy(), "reference_pose": self.ref.q_ext[k].numpy().copy()}
        if u_cmd is not None:
            out.update(command=u_cmd.numpy().copy(), applied=u.numpy().copy())
        return out


def _from_core(get, doc: str) -> property:
    return property(lambda self: get(self._core), doc=doc)


class _CoreView:
    """Read-only views of the shared tracking core, and the rendering, common to both envs."""

    _core: "_Tracking"
    reference = _from_core(lambda c: c.ref, "the sampled :class:`~mobile_nn.trajectories.Reference`")
    trajectory = _from_core(lambda c: c.trajectory, "the :class:`~mobile_nn.trajectories.Trajectory`")
    scenario = _from_core(lambda c: c.scenario, "the :class:`~mobile_nn.scenarios.Scenario`")
    true_plant = _from_core(lambda c: c.true_plant, "the true plant (axle ``L * (1 + scenario.mismatch.L)``)")
    n_steps = _from_core(lambda c: c.n_steps, "samples per episode")
    Ts = _from_core(lambda c: c.robot.Ts, "sample time (s)")
    L = _from_core(lambda c: c.robot.L, "nominal wheel base (m), the one a controller is told")
    v_max = _from_core(lambda c: c.v_max, "wheel-speed bound of the commands (m/s)")
    pose = property(lambda self: self._state(self._q), doc="the TRUE pose, (3,) or (N, 3) (a tensor)")
    measured_pose = property(lambda self: self._state(self._q_meas), doc="the pose the observation is from")

    def _state(self, q: torch.Tensor | None) -> torch.Tensor:
        if q is None:
            raise RuntimeError("call reset() first")
        return q if isinstance(self, VectorEnv) else q[0]

    def _setup(self, n: int, render_mode, normalize_actions, *core_args, **core_kwargs) -> None:
        """Check the arguments, build the core and the (not yet reset) state of ``n`` robots."""
        if not isinstance(normalize_actions, (bool, np.bool_)):
            raise ValueError(f"normalize_actions must be True or False, got {normalize_actions!r}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode {render_mode!r} is not supported; use one of {RENDER_MODES} or None")
        self.render_mode = render_mode
        self._renderer: _Renderer | None = None
        self._trails: list[list[np.ndarray]] = []  # each robot's true poses since its reset, when rendering
        self._core = _Tracking(*core_args, normalize_actions=normalize_actions, **core_kwargs)
        self._q: torch.Tensor | None = None
        self._q_meas: torch.Tensor | None = None
        self._acts: list = []
        self._k = torch.zeros(n, dtype=torch.long)

    def _start(self, rngs: list[np.random.Generator]) -> None:
        """Start robot i afresh from generator ``rngs[i]``."""
        q, acts, q_meas = zip(*(self._core.start(rng) for rng in rngs))
        self._q, self._acts, self._q_meas = torch.stack(q), list(acts), torch.stack(q_meas)
        self._k = torch.zeros(len(rngs), dtype=torch.long)
        self._trails = [[] for _ in rngs]
        self._record(self._q)

    def _record(self, q: torch.Tensor, restarted=None) -> None:
        if self.render_mode is None:  # the trails cost nothing when nothing renders
            return
        for i, trail in enumerate(self._trails):
            if restarted is not None and restarted[i]:
                trail.clear()
            trail.append(q[i].numpy().copy())
        if self.render_mode == "human":  # Gymnasium's convention: human mode draws on reset and step
            self.render()

    def render(self) -> np.ndarray | None:
        """The current (H, W, 3) uint8 frame (``rgb_array``), or draw it in the window (``human``)."""
        if self.render_mode is None:
            return None
        if not self._trails:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            self._renderer = _Renderer(self.render_mode, self._core, len(self._trails), self.metadata["render_fps"])
        return self._renderer.draw([np.stack(t) for t in self._trails], self._k.numpy())

    def close_extras(self, **kwargs) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class UnicycleTrackingEnv(_CoreView, gym.Env):
    """One robot tracking a reference trajectory under a scenario (see the module docstring).

    Args:
        trajectory: a registry name (default ``lemniscate``), a config mapping (``{"_target_": ..., **params}`` or
            ``{"name": ..., **params}``) or a :class:`~mobile_nn.trajectories.Trajectory`.
        scenario: None (nominal), a :class:`~mobile_nn.scenarios.Scenario` or a mapping of its fields (``noise_std``:
            the pose-MEASUREMENT noise, ``v_max``: the driver's wheel-speed saturation).
        Ts, L: sample time (s) and nominal wheel base (m; the true one has the mismatch).
        periods: episode length (default 1 period) when the scenario sets none; one that
            contradicts ``scenario.periods`` raises ``ValueError``.
        v_max: wheel-speed bound of the commands (m/s); commands are clipped to it.
        start_noise: optional [sx, sy, stheta], Gaussian noise drawn on reset and added to the start pose, the
            trajectory's ``start_pose()`` + ``scenario.q0_offset``.
        normalize_actions: False (default): actions are wheel speeds in m/s in [-v_max, v_max]^2, what the controllers
            output; True: [-1, 1]^2 (what RL libraries expect), scaled by ``v_max``.
        render_mode: None, ``"rgb_array"`` (``render()`` returns an (H, W, 3) uint8 frame of the reference, the robot's
            trail and body) or ``"human"`` (a matplotlib window updated every step; a warning where none can open).

    Attributes: ``pose`` (3,) the TRUE pose, ``measured_pose`` (3,) what the controller
    should see, ``k`` sample, ``reference`` (sampled), ``scenario``, ``true_plant``. ``info``
    holds ``k``, ``t`` (s), ``pose``, ``measured_pose``, ``reference_pose`` q_r(k) and, after
    a step, ``command`` (the clipped action in m/s) and ``applied`` (what the plant integrated)."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10}

    def __init__(self, trajectory=None, scenario=None, Ts: float = 0.1, L: float = 0.306,
                 periods: float | None = None, v_max: float = DEFAULT_V_MAX, start_noise=None,
                 normalize_actions: bool = False, render_mode: str | None = None):
        self._setup(1, render_mode, normalize_actions, trajectory, scenario, Ts, L, periods, v_max, start_noise)
        self.observation_space, self.action_space = self._core.observation_space, self._core.action_space

    @property
    def k(self) -> int:
        return int(self._k[0])

    def _info(self, u_cmd=None, u=None) -> dict:
        i = self._core.info(self._q, self._q_meas, self._k, u_cmd, u)
        return {key: v[0] for key, v in i.items()} | {"k": int(i["k"][0]), "t": float(i["t"][0])}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._start([self.np_random])
        return self._core.observation(self._q_meas, self._k)[0], self._info()

    def step(self, action):
        if self._q is None:
            raise RuntimeError("call reset() before step()")
        if self.k >= self._core.n_steps:
            raise RuntimeError("the episode is over (truncated); call reset()")
        u_cmd = self._core.action(action, 1)
        u, self._q, self._q_meas = self._core.advance(self._acts, self._q, self._k, u_cmd)
        self._k = self._k + 1
        reward = float(self._core.reward(self._q, self._k)[0])
        truncated = self.k >= self._core.n_steps
        self._record(self._q)
        return (self._core.observation(self._q_meas, self._k)[0], reward, False, truncated, self._info(u_cmd, u))

    def close(self) -> None:
        self.close_extras()


class UnicycleTrackingVecEnv(_CoreView, VectorEnv):
    """``num_envs`` robots on the same reference and scenario, stepped together.

    Arguments, observation, action, reward, state and infos as :class:`UnicycleTrackingEnv`, with a leading batch axis N
    (actions may be an ndarray or a tensor). The plant steps as one torch batch; each robot has its own generator and
    :class:`~mobile_nn.scenarios.Actuation`, so ``reset(seed=s)`` makes robot i the episode of a single env
    ``reset(seed=s + i)`` (Gymnasium's convention; a list of N seeds seeds the robots one by one). Autoreset is
    ``next-step`` (Gymnasium's default): the step after a robot's episode ended resets that robot from its own
    generator, ignores its action and returns reward 0; its ``command``/``applied`` rows are NaN. ``max_episode_steps``
    (what ``gymnasium.make_vec`` passes from the registered spec; None or -1: no limit) truncates longer episodes, as
    ``gymnasium.make``'s TimeLimit does for the single env. ``render()`` draws all robots in one frame."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, trajectory=None, scenario=None, Ts: float = 0.1,
                 L: float = 0.306, periods: float | None = None, v_max: float = DEFAULT_V_MAX,
                 start_noise=None, normalize_actions: bool = False, render_mode: str | None = None,
                 max_episode_steps: int | None = None):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self._setup(num_envs, render_mode, normalize_actions, trajectory, scenario, Ts, L, periods, v_max,
                    start_noise, max_episode_steps=max_episode_steps)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = self._core.observation_space, self._core.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._rngs: list[np.random.Generator] | None = None
        self._autoreset = np.zeros(num_envs, dtype=bool)

    @property
    def k(self) -> torch.Tensor:
        return self._k

    def _seed(self, seed) -> None:
        n = self.num_envs
        if isinstance(seed, (list, tuple)):
            if len(seed) != n:
                raise ValueError(f"reset(seed=...) needs {n} seeds (one per robot), got {len(seed)}")
            seeds = [None if s is None else int(s) for s in seed]
        elif seed is not None:
            seeds = [int(seed) + i for i in range(n)]
        elif self._rngs is None:
            seeds = [None] * n
        else:
            return
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        self._np_random = self._rngs[0]
        self._np_random_seed = seeds[0] if seeds[0] is not None else -1

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        self._seed(seed)
        self._start(self._rngs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        return self._core.observation(self._q_meas, self._k), self._core.info(self._q, self._q_meas, self._k)

    def step(self, actions):
        if self._q is None:
            raise RuntimeError("call reset() before step()")
        core, n = self._core, self.num_envs
        u_cmd = core.action(actions, n)
        k, again = self._k, self._autoreset
        live = [i for i in range(n) if not again[i]]
        u = torch.full((n, 2), math.nan, dtype=core.dtype)
        q, q_meas = self._q.clone(), self._q_meas.clone()
        if live:
            li = torch.as_tensor(live)
            u[li], q[li], q_meas[li] = core.advance([self._acts[i] for i in live], self._q[li], k[li], u_cmd[li])
        k = k + 1
        for i in np.flatnonzero(again):
            q[i], self._acts[i], q_meas[i] = core.start(self._rngs[i])
            k[i] = 0
        u_cmd = u_cmd.masked_fill(torch.as_tensor(again)[:, None], math.nan)
        rewards = core.reward(q, torch.clamp(k, max=core.ref.q_ext.shape[0] - 1)).astype(np.float64)
        truncated = (k >= core.n_steps).numpy()
        rewards[again] = 0.0
        truncated[again] = False
        self._q, self._q_meas, self._k = q, q_meas, k
        self._record(q, again)
        self._autoreset = truncated.copy()  # the episodes never terminate
        return (core.observation(q_meas, k), rewards, np.zeros(n, dtype=bool), truncated,
                core.info(q, q_meas, k, u_cmd, u))
