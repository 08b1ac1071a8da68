"""Collect a dataset of transitions with a fixed behaviour policy (for offline learning).

The whole collection is one ``lax.scan`` of vectorised gymnax steps; the arrays come back
in the layout of ``qlearn.replay.dataset``.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from qlearn.envs import gymnax_modules

spaces = gymnax_modules.spaces()


def uniform_policy(env, env_params) -> Callable:
    """act(key, obs) -> (actions, behaviour probabilities): uniform over the action space.

    Discrete: each action with probability 1/n. Box: uniform in [low, high], probability
    NaN (a density is not a probability).
    """
    space = env.action_space(env_params)
    if isinstance(space, spaces.Discrete):
        n = int(space.n)
        return lambda key, obs: (jax.random.randint(key, (obs.shape[0],), 0, n),
                                 jnp.full((obs.shape[0],), 1.0 / n, jnp.float32))
    shape = tuple(space.shape) or (1,)
    low = jnp.broadcast_to(jnp.asarray(space.low, jnp.float32), shape)
    high = jnp.broadcast_to(jnp.asarray(space.high, jnp.float32), shape)
    return lambda key, obs: (
        jax.random.uniform(key, (obs.shape[0],) + shape, minval=low, maxval=high),
        jnp.full((obs.shape[0],), jnp.nan, jnp.float32))


def collect(env, env_params, act: Callable, key, num_transitions: int, num_envs: int) -> dict:
    """Step ``num_envs`` envs with ``act`` until ``num_transitions`` env steps are taken.

    Args:
      env: a gymnax environment.
      env_params: its parameters.
      act: (key, obs [num_envs, *obs_shape]) -> (actions [num_envs, ...], probs [num_envs]).
      key: PRNG key.
      num_transitions: env steps to collect, summed over the envs (>= 1).
      num_envs: environments stepped in parallel.
    Returns:
      dict of numpy arrays with leading dimension num_transitions: obs, action, reward,
      terminated, last (terminated or truncated), next_obs (pre-reset), action_prob.
    """
    num_steps = -(-num_transitions // num_envs)
    key, reset_key = jax.random.split(key)
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(reset_key, num_envs), env_params)

    def step(carry, step_key):
        obs, env_state = carry
        act_key, env_key = jax.random.split(step_key)
        actions, probs = act(act_key, obs)
        next_obs, env_state, reward, terminated, truncated, info = jax.vmap(
            env.step, in_axes=(0, 0, 0, None))(jax.random.split(env_key, num_envs),
                                               env_state, actions, env_params)
        row = {"obs": obs, "action": actions, "reward": reward.astype(jnp.float32),
               "terminated": terminated, "last": jnp.logical_or(terminated, truncated),
               "next_obs": info["final_observation"], "action_prob": probs}
        return (next_obs, env_state), row

    run = jax.jit(lambda k: jax.lax.scan(step, (obs, env_state),
                                         jax.random.split(k, num_steps))[1])
    rows = jax.device_get(run(key))
    return {name: value.reshape((-1,) + value.shape[2:])[:num_transitions]
            for name, value in rows.items()}


def exploration_policy(agent, params, env, env_params, key, step, hyperparams) -> Callable:
    """act(key, obs) -> (actions, behaviour probabilities) of ``agent``'s exploration
    policy at ``step`` env steps with the fixed parameters ``params`` (one seed)."""
    reset_key, init_key = jax.random.split(key)
    obs, _ = env.reset(reset_key, env_params)
    state = agent.init(init_key, obs, hyperparams).replace(params=params)  # only params act
    return lambda k, o: agent.act(state, hyperparams, k, o, step)
