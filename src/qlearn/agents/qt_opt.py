"""QT-Opt (Kalashnikov et al. 2018): Q-learning over continuous actions with the
cross-entropy method (CEM) as the argmax.

Two critics Q_1, Q_2 (MLPs on state and action) are trained to the same target

    y = r + discount * min(Q'_1, Q'_2)(s', a*),   a* = CEM-argmax_a Q'_1(s', a)

where Q'_i are Polyak-averaged copies of the critics (clipped double Q, as in QT-Opt).
Acting uses the CEM argmax of the online Q_1, perturbed by Gaussian noise, or a uniform
random action with probability epsilon. Pure functions over an explicit state, as in
``qlearn.agents.dqn``: float hyperparameters are a traced ``hyperparams`` dict, counts
come from the frozen config (``QTOptConfig``, in ``qlearn.agents.configs``). The state
carries its own PRNG key for the CEM of the targets (split at every update).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from qlearn.core.hyperparams import traced_floats
from qlearn.core import exploration, losses, schedules, targets
from qlearn.agents import optimizers
from qlearn.core.cem import cem_maximize
from qlearn.agents.configs import QTOptConfig
from qlearn.networks.critic import MLPCritic
from qlearn.replay import uniform
from qlearn.replay.uniform import Transition

NUM_CRITICS = 2


def hyperparams(config: QTOptConfig) -> dict[str, jax.Array]:
    """The traced float hyperparameters of ``config`` as float32 scalars."""
    return traced_floats(config)


@struct.dataclass
class QTOptState:
    params: Any  # both critics, stacked on a leading axis of size NUM_CRITICS
    target_params: Any
    opt_state: Any
    key: jax.Array  # for the CEM of the TD targets


class QTOpt:
    """QT-Opt's pure functions for a given config and box action space [low, high]."""

    def __init__(self, config: QTOptConfig, low, high):
        self.config = config
        self.low = jnp.asarray(low, jnp.float32)
        self.high = jnp.asarray(high, jnp.float32)
        self.action_shape = self.low.shape
        self.network = MLPCritic(hidden_sizes=config.hidden_sizes)

    @classmethod
    def for_space(cls, config: QTOptConfig, space, total_updates=None, total_steps=1):
        """The agent for an env's box action space (``qlearn.agents.registry``)."""
        return cls(config, space.low, space.high)

    # ----- critics ---------------------------------------------------------------------
    def critic_values(self, params, obs, actions):
        """Every critic's Q: obs [B, *obs_shape], actions [B, D] -> [NUM_CRITICS, B]."""
        return jax.vmap(self.network.apply, in_axes=(0, None, None))(params, obs, actions)

    def _critic(self, params, index: int):
        return jax.tree_util.tree_map(lambda x: x[index], params)

    def cem_argmax(self, params, obs, key, hyperparams):
        """CEM maximum of the first critic of ``params`` at each state.

        Returns (actions [B, D], their Q_1 [B]). Cost: cem_num_iterations x
        cem_num_samples critic evaluations per state.
        """
        c = self.config
        critic = self._critic(params, 0)
        batch = obs.shape[0]
        flat_obs = jnp.reshape(obs, (batch, -1))

        def score(samples):  # [B, N, D] -> [B, N]
            n = samples.shape[1]
            repeated = jnp.repeat(flat_obs, n, axis=0)
            q = self.network.apply(critic, repeated, samples.reshape((batch * n, -1)))
            return q.reshape((batch, n))

        half_range = (self.high - self.low) / 2
        centre = jnp.broadcast_to((self.high + self.low) / 2, (batch,) + self.action_shape)
        result = cem_maximize(score, key, self.low, self.high, centre,
                              hyperparams["cem_init_std"] * half_range, c.cem_num_samples,
                              c.cem_num_elites, c.cem_num_iterations)
        return result.action, result.score

    # ----- the agent interface of qlearn.loops -----------------------------------------
    def init(self, key, example_obs, hyperparams) -> QTOptState:
        """Fresh critics (targets = online), optimiser state and CEM key."""
        key, *critic_keys = jax.random.split(key, NUM_CRITICS + 1)
        obs = jnp.asarray(example_obs)[None]
        action = jnp.zeros((1,) + self.action_shape, jnp.float32)
        params = jax.vmap(lambda k: self.network.init(k, obs, action))(jnp.stack(critic_keys))
        return QTOptState(params, params, optimizers.make(hyperparams).init(params), key)

    def example_action(self):
        """One unbatched action, shaped as replay stores it."""
        return jnp.zeros(self.action_shape, jnp.float32)

    def random_actions(self, key, n: int):
        """n actions drawn uniformly from the box. Returns [n, D]."""
        return jax.random.uniform(key, (n,) + self.action_shape, minval=self.low,
                                  maxval=self.high)

    def exploration_parameter(self, hyperparams, step):
        """epsilon (probability of a uniform random action) at ``step`` env steps."""
        c = self.config
        return schedules.make_schedule(c.epsilon_schedule, hyperparams["epsilon_start"],
                                       hyperparams["epsilon_end"], c.epsilon_decay_steps)(step)

    def act(self, state: QTOptState, hyperparams, key, obs, step):
        """Exploratory actions for a batch of observations.

        Returns:
          actions [B, D] and NaN behaviour probabilities [B] (a clipped Gaussian mixed
          with a uniform draw has no density worth storing).
        """
        cem_key, noise_key = jax.random.split(key)
        greedy, _ = self.cem_argmax(state.params, obs, cem_key, hyperparams)
        noise_std = hyperparams["noise_std"] * (self.high - self.low) / 2
        epsilon = self.exploration_parameter(hyperparams, step)
        keys = jax.random.split(noise_key, obs.shape[0])
        actions = jax.vmap(exploration.gaussian_or_uniform_action,
                           in_axes=(0, 0, None, None, None, None))(
            keys, greedy, self.low, self.high, noise_std, epsilon)
        return actions, jnp.full((obs.shape[0],), jnp.nan, jnp.float32)

    def greedy(self, params, obs, key, hyperparams):
        """CEM-greedy actions [B, D] and their Q_1 [B] (the held-out "max-Q")."""
        return self.cem_argmax(params, obs, key, hyperparams)

    def sample(self, buffer: uniform.ReplayBuffer, key, stride: int) -> Transition:
        """A batch of single transitions from replay (one-step targets; stride unused)."""
        return uniform.sample(buffer, key, self.config.batch_size)

    def loss(self, params, target_params, hyperparams, batch: Transition, key):
        """Mean TD loss over both critics and the batch, and the TD errors [2, B].

        Target: y = r + discount * min(Q'_1, Q'_2)(s', a*), a* = CEM-argmax Q'_1(s', .).
        """
        a_star, _ = self.cem_argmax(target_params, batch.next_obs, key, hyperparams)
        q_t = self.critic_values(target_params, batch.next_obs, a_star)
        y = jax.vmap(targets.clipped_double_q_target)(batch.reward, batch.discount,
                                                      q_t[0], q_t[1])
        q_tm1 = self.critic_values(params, batch.obs, batch.action)
        td = y[None] - q_tm1
        return losses.td_loss(td.reshape(-1), self.config.loss), td

    def update(self, state: QTOptState, hyperparams, batch: Transition):
        """One gradient step on both critics. Returns (new state, stats: {"loss",
        "abs_td"}, the batch's mean loss and mean |TD error| over both critics)."""
        key, cem_key = jax.random.split(state.key)
        (loss, td), grads = jax.value_and_grad(self.loss, has_aux=True)(
            state.params, state.target_params, hyperparams, batch, cem_key)
        updates, opt_state = optimizers.make(hyperparams).update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return (QTOptState(params, state.target_params, opt_state, key),
                {"loss": loss, "abs_td": jnp.mean(jnp.abs(td))})

    def learning_rate(self, state: QTOptState, hyperparams):
        """The (constant) step size."""
        return optimizers.current_rate(hyperparams, state.opt_state)

    def update_target(self, state: QTOptState, hyperparams) -> QTOptState:
        """target <- tau * online + (1 - tau) * target (Polyak averaging)."""
        target = optax.incremental_update(state.params, state.target_params, hyperparams["tau"])
        return state.replace(target_params=target)
