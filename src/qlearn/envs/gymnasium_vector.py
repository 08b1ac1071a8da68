"""Gymnasium environments for the host loop: ids, env objects or factories -> vector envs."""

from __future__ import annotations

from typing import Callable

import gymnasium as gym
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv

from qlearn.envs import atari
from qlearn.errors import ConfigError


def env_factory(env, repeat_action_probability: float = 0.0,
                render_mode: str | None = None) -> Callable[[], gym.Env]:
    """A zero-argument callable building one env.

    Args:
      env: a Gymnasium id (``ALE/...`` ids get DQN's Atari preprocessing,
        ``qlearn.envs.atari``) or a callable returning a ``gymnasium.Env``.
      repeat_action_probability: sticky actions; only Atari ids support it here.
    Raises:
      ConfigError: an id Gymnasium does not know, or sticky actions on a non-Atari id.
    """
    if callable(env) and not isinstance(env, str):
        return env
    if atari.is_atari(env):
        try:
            atari.register()
        except ImportError:
            raise ConfigError("env", env, "needs ale-py (pip install ale-py)") from None
    try:
        gym.spec(env)
    except (gym.error.Error, TypeError):
        from qlearn.envs import registry

        raise ConfigError("env", env, f"unknown environment: neither a registered Gymnasium "
                          f"id nor one of {', '.join(registry.known_ids())}") from None
    if atari.is_atari(env):
        return lambda: atari.make_atari(env, repeat_action_probability, render_mode)
    if repeat_action_probability > 0:
        raise ConfigError("repeat_action_probability", repeat_action_probability,
                          "is supported on gymnax and Atari ids only; must be 0 here")
    return lambda: gym.make(env, render_mode=render_mode)


def make_vector(factory: Callable[[], gym.Env], num_envs: int) -> VectorEnv:
    """``num_envs`` copies stepped in this process, autoreset in the same step (the
    pre-reset observation in ``info["final_obs"]``)."""
    return SyncVectorEnv([factory for _ in range(num_envs)],
                         autoreset_mode=AutoresetMode.SAME_STEP)


def autoreset_mode(envs: VectorEnv) -> AutoresetMode:
    """The vector env's autoreset mode (Gymnasium's default is NEXT_STEP).

    The attribute is read first: Gymnasium's vector envs also write the mode into their
    sub-envs' ``metadata`` dict, which may be a class attribute shared by other vector
    envs of the same env class.
    """
    mode = getattr(envs, "autoreset_mode", None) or envs.metadata.get(
        "autoreset_mode", AutoresetMode.NEXT_STEP)
    return AutoresetMode(mode) if not isinstance(mode, AutoresetMode) else mode

