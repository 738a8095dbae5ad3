"""PPO (stable-baselines3) against the project's controllers, on the Gymnasium env.

Trains SB3's PPO on ``mobile_nn/UnicycleTracking-v0`` (normalised actions, start-pose
noise), then drives the same env, with the same reward and the same reset seeds, with the
PPO policy, the project's neural controller (a run of ``scripts/train.py``), Kanayama's
law and zero wheel speeds, and writes the returns to ``benchmarks/results/rl_ppo.json``.
It also times SB3 with all its defaults on the registered env (``make_vec_env(ENV_ID)``,
``PPO("MlpPolicy", venv).learn(8000)``, ``evaluate_policy``, a rendered frame)::

    python benchmarks/rl_ppo.py                 # trains the default config first (25-40 s)
    python benchmarks/rl_ppo.py --run outputs/runs/<date>/<time>
    python benchmarks/rl_ppo.py --quick --out rl_ppo_quick.json   # a smoke run, under a minute

Needs the ``gym`` and ``rl`` extras (``pip install 'mobile-nn[gym,rl]'``).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, RESULTS, machine, run_timed, train_cmd  # noqa: E402

sys.path.insert(0, str(REPO))
try:
    import gymnasium
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize
except ImportError as e:
    sys.exit(f"rl_ppo.py needs the gym and rl extras (pip install 'mobile-nn[gym,rl]'): {e}")

import mobile_nn.envs  # noqa: E402,F401  (registers the id)
from mobile_nn.baselines import Kanayama  # noqa: E402
from mobile_nn.checkpoint import atomic_write_bytes  # noqa: E402
from mobile_nn.envs import ENV_ID  # noqa: E402
from mobile_nn.errors import CheckpointError  # noqa: E402
from mobile_nn.policy import load_policy  # noqa: E402

#: the env every controller drives: the default lemniscate, one period, nominal plant,
#: start pose off by N(0, 5 cm / 5 cm / 0.1 rad) so that the seeds differ
ENV_KWARGS = {"normalize_actions": True, "start_noise": [0.05, 0.05, 0.1]}
#: PPO's settings: SB3's defaults except the rollout split over 4 envs, a shorter discount
#: horizon (--gamma) and less initial exploration (--log-std-init; SB3's std of 1 is half
#: the wheel-speed range)
PPO_KWARGS = {"n_steps": 512, "batch_size": 64, "n_epochs": 10, "gamma": 0.9, "gae_lambda": 0.95,
              "learning_rate": 3e-4, "policy_kwargs": {"log_std_init": -1.0}}
N_ENVS = 4
EVAL_SEED0 = 1000  # evaluation resets: seeds 1000, 1001, ... (training resets use 0..3)


def episode(env, act, seed: int) -> float:
    """Return of one episode from ``reset(seed=seed)``; ``act(obs, info) -> action``."""
    obs, info = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        obs, r, terminated, truncated, info = env.step(act(obs, info))
        total += r
        done = terminated or truncated
    return total


def controllers(env, model, obs_norm, policy) -> dict:
    """name -> act(obs, info): each sees the measured pose (or the observation) only."""
    base = env.unwrapped
    scale = np.float32(1.0 / base.v_max)  # wheel speeds (m/s) -> the normalised action
    kan = Kanayama(L=base.L, v_max=base.v_max)

    def ppo(obs, info):
        return model.predict(obs_norm.normalize_obs(obs), deterministic=True)[0]

    def neural(obs, info):
        if info["k"] == 0:
            policy.reset(info["measured_pose"])
        return np.asarray(policy.step(info["measured_pose"], info["t"]), dtype=np.float32) * scale

    def kanayama(obs, info):
        if info["k"] == 0:
            kan.reset(base.measured_pose, base.reference)
        return kan.act(base.k, base.measured_pose, base.reference).numpy().astype(np.float32) * scale

    def zero(obs, info):
        return np.zeros(2, dtype=np.float32)

    return {"ppo": ppo, "neural": neural, "kanayama": kanayama, "zero": zero}


def neural_run(args, workdir: Path) -> tuple[Path, float | None]:
    if args.run:
        return Path(args.run), None
    run = workdir / "neural_run"
    overrides = ["experiment=smoke"] if args.quick else []
    dt, _ = run_timed(train_cmd(run, *overrides, "figures=false"))
    return run, dt


def sb3_defaults(steps: int) -> dict:
    """SB3 with its defaults on the registered env, timed: what a first user would run."""
    from stable_baselines3.common.evaluation import evaluate_policy

    t = time.perf_counter()
    venv = make_vec_env(ENV_ID, seed=0)  # one env, Monitor, render_mode="rgb_array"
    model = PPO("MlpPolicy", venv, seed=0, device="cpu").learn(steps)
    learn_s = time.perf_counter() - t
    mean, std = evaluate_policy(model, venv, n_eval_episodes=5)
    frame = venv.render()
    return {"learn_s": learn_s, "timesteps": int(model.num_timesteps), "eval_return_mean": float(mean),
            "eval_return_std": float(std), "total_s": time.perf_counter() - t,
            "frame": {"shape": list(frame.shape), "dtype": str(frame.dtype)}}


def write_json(path: Path, result: dict) -> None:
    atomic_write_bytes(path, (json.dumps(result, indent=2, sort_keys=True) + "\n").encode())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", help="run directory of scripts/train.py (default: train the default config)")
    ap.add_argument("--steps", type=int, default=100_000, help="PPO environment steps (default 100000)")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes (seeds) per controller")
    ap.add_argument("--seed", type=int, default=0, help="PPO's seed")
    ap.add_argument("--gamma", type=float, default=PPO_KWARGS["gamma"], help="PPO's discount")
    ap.add_argument("--log-std-init", type=float, default=PPO_KWARGS["policy_kwargs"]["log_std_init"],
                    help="PPO's initial log standard deviation of the actions")
    ap.add_argument("--quick", action="store_true", help="smoke sizes: 2048 PPO steps, 3 episodes, a smoke run")
    ap.add_argument("--out", help=f"JSON output (default {RESULTS / 'rl_ppo.json'})")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.episodes = 2048, 3
    if args.steps < 1 or args.episodes < 1:
        ap.error("--steps and --episodes must be positive")
    if not 0 < args.gamma <= 1:
        ap.error(f"--gamma must be in (0, 1], got {args.gamma}")
    ppo_kwargs = {**PPO_KWARGS, "gamma": args.gamma, "policy_kwargs": {"log_std_init": args.log_std_init}}
    torch.set_num_threads(1)  # small networks: one thread is fastest (and reproducible)
    out = Path(args.out) if args.out else RESULTS / "rl_ppo.json"
    start = machine()

    with tempfile.TemporaryDirectory() as tmp:
        run, train_s = neural_run(args, Path(tmp))
        try:
            policy = load_policy(run)
        except (CheckpointError, ValueError) as e:
            sys.exit(f"--run: {e}")
        env = gymnasium.make(ENV_ID, **ENV_KWARGS)
        base = env.unwrapped
        if abs(policy.Ts - base.Ts) > 1e-12 or policy.trajectory is None or \
                type(policy.trajectory) is not type(base.trajectory):
            sys.exit(f"--run {run}: its controller was trained for another trajectory or Ts than the env's "
                     f"({type(base.trajectory).__name__}, Ts={base.Ts})")

        defaults = sb3_defaults(1024 if args.quick else 8000)
        venv = VecNormalize(make_vec_env(ENV_ID, n_envs=N_ENVS, seed=args.seed, env_kwargs=ENV_KWARGS),
                            gamma=args.gamma)
        model = PPO("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0, **ppo_kwargs)
        t = time.perf_counter()
        model.learn(args.steps)
        ppo_s = time.perf_counter() - t
        venv.training = False

        seeds = list(range(EVAL_SEED0, EVAL_SEED0 + args.episodes))
        results = {}
        for name, act in controllers(env, model, venv, policy).items():
            returns = [episode(env, act, s) for s in seeds]
            results[name] = {"return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
                             "mse_mean": float(-np.mean(returns) / base.n_steps), "returns": returns}
        neural_metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").is_file() else {}

    result = {
        "command": " ".join(["python benchmarks/rl_ppo.py", *(sys.argv[1:] if argv is None else argv)]),
        "env": {"id": ENV_ID, "kwargs": ENV_KWARGS, "n_steps": base.n_steps, "eval_seeds": seeds,
                "reward": "-(dx^2 + dy^2 + wrap(dtheta)^2) per step; return = sum over the episode"},
        "ppo": {"timesteps": int(model.num_timesteps), "n_envs": N_ENVS, "seed": args.seed, "train_s": ppo_s,
                "steps_per_s": model.num_timesteps / ppo_s, "vec_normalize": True,
                "kwargs": ppo_kwargs, "stable_baselines3": sys.modules["stable_baselines3"].__version__},
        "neural": {"run": str(args.run) if args.run else "scripts/train.py" + (" experiment=smoke" if args.quick else ""),
                   "train_s": train_s, "tracking_mse": neural_metrics.get("tracking.mse")},
        "controllers": results,
        "sb3_defaults": defaults,
        "machine": {**start, "loadavg_end": machine()["loadavg_start"]},
    }
    write_json(out, result)
    width = max(map(len, results))
    print(f"{'controller':<{width}}  return (mean +- std over {len(seeds)} seeds)  per-step MSE")
    for name, r in results.items():
        print(f"{name:<{width}}  {r['return_mean']:12.4f} +- {r['return_std']:.4f}  {r['mse_mean']:.3g}")
    print(f"PPO: {model.num_timesteps} steps in {ppo_s:.1f} s. SB3 defaults: {defaults['timesteps']} steps "
          f"learnt in {defaults['learn_s']:.1f} s, return {defaults['eval_return_mean']:.2f}. Wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
