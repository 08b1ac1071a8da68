"""Environment ids: gymnax's registered environments plus qlearn's own."""

from __future__ import annotations

import gymnax
from gymnax.environments import spaces

from qlearn.envs.probes import PROBES
from qlearn.errors import ConfigError

# gymnax environments that need data downloads or are not single-agent Markov tasks.
_EXCLUDED = {"MNISTBandit-bsuite"}


def known_ids() -> list[str]:
    """Every id ``make`` accepts."""
    return [i for i in gymnax.registered_envs if i not in _EXCLUDED] + list(PROBES)


def make(env_id: str):
    """Build (env, env_params) for a JAX-native environment id.

    Raises:
      ConfigError: the id is unknown.
    """
    if env_id in PROBES:
        env = PROBES[env_id]()
        return env, env.default_params
    if env_id in _EXCLUDED or env_id not in gymnax.registered_envs:
        raise ConfigError("env", env_id, f"unknown environment; allowed: {', '.join(known_ids())}")
    return gymnax.make(env_id)


def discrete_action_count(env, env_params, env_id: str) -> int:
    """Number of discrete actions, or a ConfigError for a continuous action space."""
    space = env.action_space(env_params)
    if not isinstance(space, spaces.Discrete):
        raise ConfigError(
            "env", env_id, "has a continuous action space; DQN needs discrete actions"
        )
    return int(space.n)
