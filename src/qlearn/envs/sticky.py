"""Sticky actions for gymnax environments (Machado et al. 2018, Section 5.2).

At every step, with probability ``repeat_action_probability`` the environment ignores the
agent's action and repeats the action it executed at the previous step. MinAtar (Young &
Tian 2019) uses p = 0.1; gymnax's MinAtar ports have no such option, so this wrapper adds
it to any gymnax environment.

The previously executed action lives in the environment state and is cleared at every
episode start (reset or gymnax's automatic reset): the first step of an episode always
executes the agent's action, so an action never sticks across an episode boundary.
(MinAtar's own code resets its last action to 0, so it may repeat a no-op at the first
step; here there is nothing to repeat.)
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from qlearn.envs import gymnax_modules

environment = gymnax_modules.environment()


@struct.dataclass
class StickyState:
    inner: Any  # the wrapped environment's state
    previous_action: jax.Array  # int32, the action executed at the previous step
    has_previous: jax.Array  # bool, False at an episode start


class StickyActions(environment.Environment):
    """Wrap a gymnax environment so that actions stick with probability p.

    The wrapped environment's params are used unchanged; ``p`` is a Python float fixed
    when the wrapper is built (an environment setting, not a learning hyperparameter).
    ``info["executed_action"]`` is the action the environment really executed.
    """

    def __init__(self, env: environment.Environment, repeat_action_probability: float):
        super().__init__()
        self.env = env
        self.repeat_action_probability = float(repeat_action_probability)

    @property
    def default_params(self):
        return self.env.default_params

    def step_env(self, key, state: StickyState, action, params):
        stick_key, step_key = jax.random.split(key)
        stick = jnp.logical_and(
            state.has_previous,
            jax.random.uniform(stick_key) < self.repeat_action_probability)
        executed = jnp.where(stick, state.previous_action, jnp.asarray(action, jnp.int32))
        obs, inner, reward, terminated, info = self.env.step_env(step_key, state.inner,
                                                                 executed, params)
        info = {**info, "executed_action": executed}
        return obs, StickyState(inner, executed, jnp.bool_(True)), reward, terminated, info

    def reset_env(self, key, params):
        obs, inner = self.env.reset_env(key, params)
        return obs, StickyState(inner, jnp.int32(0), jnp.bool_(False))

    def is_truncated(self, state: StickyState, params):
        return self.env.is_truncated(state.inner, params)

    def is_terminated(self, state: StickyState, params):
        return self.env.is_terminated(state.inner, params)

    @property
    def name(self) -> str:
        return f"Sticky{self.env.name}"

    @property
    def num_actions(self) -> int:
        return self.env.num_actions

    def action_space(self, params):
        return self.env.action_space(params)

    def observation_space(self, params):
        return self.env.observation_space(params)

    def state_space(self, params):
        return self.env.state_space(params)
