"""Probe environments whose exact Q-values are known, for testing learning code.

Each is a JAX-native gymnax environment. With discount gamma the true values are:

* ``Probe-Constant``: one action, reward 1, ends after one step. Q = 1.
* ``Probe-RewardByObs``: obs is -1 or +1 at random, reward = obs, ends after one step.
  Q(obs) = obs.
* ``Probe-TwoStep``: obs [1, 0] then [0, 1]; reward 0 then 1; ends after two steps.
  Q(s0) = gamma, Q(s1) = 1.
* ``Probe-RewardByAction``: two actions, reward +1 for action 1 and -1 for action 0, ends
  after one step. Q(a0) = -1, Q(a1) = +1.
* ``Probe-TimeLimit``: one constant obs, reward 1 every step, never terminates; the time
  limit truncates every episode after 5 steps. Truncation bootstraps, so
  Q = 1 / (1 - gamma).
* ``MaximizationBias``: Sutton & Barto's Example 6.7 with ten actions. From state A
  (obs [1, 0]) action 0 ends the episode with reward 0 and every other action moves to
  state B (obs [0, 1]) with reward 0; from B every action ends the episode with a reward
  drawn from N(-0.1, 1). True values: Q(A, 0) = 0, Q(A, a > 0) = -0.1 gamma,
  Q(B, a) = -0.1. The max over noisy estimates of Q(B, .) makes Q-learning over-estimate
  Q(A, a > 0) and prefer going to B; Double Q-learning shrinks that bias.
* ``Probe-OffPolicy``: TwoStep with two actions: from s0 both actions lead to s1 with
  reward 0; from s1 action 1 gives +1 and action 0 gives -1, and the episode ends. Under
  the greedy target policy Q(s0, .) = gamma, Q(s1) = [-1, +1]. An exploring behaviour
  policy takes action 0 at s1 often, so an uncorrected 2-step return from s0 averages
  gamma * E_mu[r] (0 for a uniform mu) and is wrong; the off-policy corrections are not.
* ``Probe-Terminate5``: the same as ``Probe-TimeLimit``, but the episode TERMINATES after 5 steps. The obs does
  not reveal time, so with squared loss and every step equally often in replay the least
  squares fixed point is Q = 1 + gamma * (4/5) * Q, i.e. Q = 1 / (1 - 0.8 gamma).
* ``Probe-ContinuousTwoStep``: a box action a in [-1, 1]; obs [1, 0] then [0, 1]; reward
  1 - (a - c_t)^2 with c = -0.5 at the first step and +0.5 at the second; ends after two
  steps. Q(s1, a) = 1 - (a - 0.5)^2 and Q(s0, a) = 1 - (a + 0.5)^2 + gamma, maximised at
  a = -0.5 (s0) and +0.5 (s1), so the target must find the next state's argmax.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from qlearn.envs import gymnax_modules

environment = gymnax_modules.environment()
spaces = gymnax_modules.spaces()


@struct.dataclass
class ProbeState(environment.EnvState):
    time: int
    sign: jax.Array


class ProbeEnv(environment.Environment):
    """Base class: subclasses set the lengths and define ``_obs`` and ``_reward``."""

    episode_length = 1
    terminates = True  # False: the episode ends only by the time limit (truncation)
    obs_size = 1
    actions = 1

    @property
    def default_params(self) -> environment.EnvParams:
        limit = self.episode_length if not self.terminates else 10 * self.episode_length
        return environment.EnvParams(max_steps_in_episode=limit)

    def _obs(self, state):
        return jnp.zeros((self.obs_size,), jnp.float32)

    def _reward(self, state, action):
        return jnp.float32(1.0)

    def step_env(self, key, state, action, params):
        reward = self._reward(state, action)
        state = state.replace(time=state.time + 1)
        terminated = jnp.logical_and(self.terminates, state.time >= self.episode_length)
        return self._obs(state), state, reward, terminated, {}

    def reset_env(self, key, params):
        sign = jnp.where(jax.random.bernoulli(key), 1.0, -1.0).astype(jnp.float32)
        state = ProbeState(time=0, sign=sign)
        return self._obs(state), state

    def get_obs(self, state, params=None, key=None):
        return self._obs(state)

    def is_terminated(self, state, params):
        return jnp.logical_and(self.terminates, state.time >= self.episode_length)

    @property
    def name(self) -> str:
        return type(self).__name__

    @property
    def num_actions(self) -> int:
        return self.actions

    def action_space(self, params=None):
        return spaces.Discrete(self.actions)

    def observation_space(self, params):
        return spaces.Box(-1.0, 1.0, (self.obs_size,), jnp.float32)


class ConstantReward(ProbeEnv):
    pass


class RewardByObs(ProbeEnv):
    def _obs(self, state):
        return jnp.reshape(state.sign, (1,))

    def _reward(self, state, action):
        return state.sign


class TwoStep(ProbeEnv):
    episode_length = 2
    obs_size = 2

    def _obs(self, state):
        return jax.nn.one_hot(jnp.minimum(state.time, 1), 2, dtype=jnp.float32)

    def _reward(self, state, action):
        return jnp.where(state.time == 1, 1.0, 0.0).astype(jnp.float32)


class RewardByAction(ProbeEnv):
    actions = 2

    def _reward(self, state, action):
        return jnp.where(action == 1, 1.0, -1.0).astype(jnp.float32)


class TimeLimit(ProbeEnv):
    episode_length = 5
    terminates = False


class Terminate5(ProbeEnv):
    episode_length = 5


class OffPolicy(TwoStep):
    actions = 2

    def _reward(self, state, action):
        return jnp.where(state.time == 1, jnp.where(action == 1, 1.0, -1.0),
                         0.0).astype(jnp.float32)


class MaximizationBias(ProbeEnv):
    episode_length = 2
    obs_size = 2
    actions = 10
    mean_reward_b = -0.1

    def _obs(self, state):
        # sign holds the position: -1 in A, +1 in B (reset draws it, step_env sets it)
        return jnp.where(state.sign > 0, jnp.array([0.0, 1.0]), jnp.array([1.0, 0.0]))

    def reset_env(self, key, params):
        state = ProbeState(time=0, sign=jnp.float32(-1.0))
        return self._obs(state), state

    def step_env(self, key, state, action, params):
        in_b = state.sign > 0
        reward = jnp.where(in_b, self.mean_reward_b + jax.random.normal(key), 0.0)
        terminated = jnp.logical_or(in_b, action == 0)
        state = state.replace(time=state.time + 1, sign=jnp.float32(1.0))
        return self._obs(state), state, reward.astype(jnp.float32), terminated, {}


class ContinuousTwoStep(TwoStep):
    optimal_actions = (-0.5, 0.5)

    def _reward(self, state, action):
        centre = jnp.where(state.time == 0, self.optimal_actions[0], self.optimal_actions[1])
        return (1.0 - jnp.square(jnp.reshape(action, ()) - centre)).astype(jnp.float32)

    def action_space(self, params=None):
        return spaces.Box(-1.0, 1.0, (1,), jnp.float32)


PROBES = {
    "Probe-Constant": ConstantReward,
    "Probe-RewardByObs": RewardByObs,
    "Probe-TwoStep": TwoStep,
    "Probe-RewardByAction": RewardByAction,
    "Probe-TimeLimit": TimeLimit,
    "Probe-Terminate5": Terminate5,
    "Probe-OffPolicy": OffPolicy,
    "MaximizationBias": MaximizationBias,
    "Probe-ContinuousTwoStep": ContinuousTwoStep,
}
