"""Gymnasium environments (optional extra: ``pip install 'mobile-nn[gym]'``).

Importing this package registers ``mobile_nn/UnicycleTracking-v0``::

    import gymnasium
    import mobile_nn.envs  # noqa: F401  (registers the id)

    env = gymnasium.make("mobile_nn/UnicycleTracking-v0", trajectory="lemniscate",
                         scenario={"noise_std": [0.05, 0.05, 0.1], "v_max": 1.5})

The arguments are :class:`UnicycleTrackingEnv`'s; ``gymnasium.make_vec(..., num_envs=N)``
builds the torch-batched :class:`UnicycleTrackingVecEnv`. The registered ``max_episode_steps`` is
:data:`DEFAULT_STEPS`, the episode of the defaults (one lemniscate period); a longer episode
needs ``max_episode_steps=env.unwrapped.n_steps`` (or -1) passed to ``make``."""
try:
    import gymnasium  # noqa: F401
except ImportError:  # pragma: no cover - depends on the installed extras
    raise ImportError("mobile_nn.envs needs gymnasium: pip install 'mobile-nn[gym]'") from None

from gymnasium.envs.registration import register, registry

from .tracking import (DEFAULT_STEPS, OBSERVATION, RENDER_MODES, SCENARIO_KEYS, UnicycleTrackingEnv,
                       UnicycleTrackingVecEnv, parse_scenario)

__all__ = ["ENV_ID", "DEFAULT_STEPS", "RENDER_MODES", "UnicycleTrackingEnv", "UnicycleTrackingVecEnv",
           "OBSERVATION", "SCENARIO_KEYS", "parse_scenario"]

ENV_ID = "mobile_nn/UnicycleTracking-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="mobile_nn.envs.tracking:UnicycleTrackingEnv",
             vector_entry_point="mobile_nn.envs.tracking:UnicycleTrackingVecEnv", max_episode_steps=DEFAULT_STEPS)
