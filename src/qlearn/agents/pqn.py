"""PQN, parallel Q-learning (Gallici et al., "Simplifying Deep Temporal Difference
Learning", ICLR 2025): no replay buffer and no target network.

Many vectorised envs collect a short rollout with epsilon-greedy actions; Q(lambda)
targets are computed backwards over the rollout (Peng's form, no trace cut) from the
Q-values of the parameters that collected it,

    G_t = r_t + discount_t ((1 - lambda) max_a Q(s'_t, a) + lambda G_{t+1}),

with G_t = r_t + discount_t max_a Q(s'_t, a) where the episode ends at t (a termination
has discount 0; a truncation bootstraps from the PRE-reset observation s'_t) and at the
last step of the rollout; then ``num_epochs`` passes of ``num_minibatches`` minibatch
updates regress Q(s_t, a_t) on G_t. LayerNorm in the network makes the TD fixed point
stable without a target network (the paper's analysis). The rollout and the minibatches
are the loop's (``qlearn.loops.rollout``); the targets are ``qlearn.core.multistep``'s
one recursion (``lambda_returns``). Pure functions over an explicit state, float
hyperparameters traced, as ``qlearn.agents.dqn``; ``PQNConfig`` is defined in
``qlearn.agents.configs``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from qlearn.core import exploration, losses, multistep, schedules
from qlearn.agents import optimizers
from qlearn.agents.configs import PQNConfig
from qlearn.networks.catalog import make_network



@struct.dataclass
class PQNState:
    """``params``: the network's Flax variables, {"params": ...} and, with batch_norm,
    {"batch_stats": ...} (the running averages, so that they are checkpointed, vmapped
    over seeds and kept with the best parameters like the weights); ``opt_state``: the
    optimiser's, over the "params" collection only."""

    params: Any
    opt_state: Any


def split_variables(variables) -> tuple[dict, dict]:
    """(the trainable {"params": ...}, the other collections: {"batch_stats": ...} or {})."""
    return ({"params": variables["params"]},
            {name: value for name, value in variables.items() if name != "params"})


class PQN:
    """PQN's pure functions for a given config, number of actions and run length.

    Args:
      config: PQNConfig.
      num_actions: discrete actions of the env.
      total_updates: gradient steps of the whole run (the linear step-size decay's length).
    """

    def __init__(self, config: PQNConfig, num_actions: int, total_updates: int = 1):
        self.config = config
        self.num_actions = num_actions
        self.total_updates = max(1, int(total_updates))
        self.network = make_network(config.network, num_actions, config.hidden_sizes,
                                    config.norm)

    @classmethod
    def for_space(cls, config: PQNConfig, space, total_updates=None, total_steps=1):
        """The agent for an env's discrete action space (``qlearn.agents.registry``)."""
        return cls(config, space.num_actions, total_updates or 1)

    def _optimizer(self, hyperparams) -> optax.GradientTransformation:
        c = self.config
        return optimizers.make(hyperparams, c.optimizer, c.learning_rate_decay,
                               self.total_updates)

    def init(self, key, example_obs, hyperparams) -> PQNState:
        """Fresh parameters and optimiser state. example_obs: one observation."""
        variables = self.network.init(key, jnp.asarray(example_obs)[None])
        trainable, _ = split_variables(variables)
        return PQNState(variables, self._optimizer(hyperparams).init(trainable))

    def q_values(self, params, obs):
        """obs: [batch, *obs_shape] -> [batch, num_actions]; ``params``: the variables
        (with batch_norm, normalised by the running averages: acting, targets, evaluation)."""
        return self.network.apply(params, obs)

    def learning_q_values(self, trainable, batch_stats, obs):
        """The learning forward pass: Q-values [batch, num_actions] and the other
        collections after it. With batch_norm, normalised by this batch's statistics,
        and the running averages updated (Flax's momentum 0.99); otherwise as q_values
        and ``batch_stats`` ({}) unchanged."""
        if self.config.norm != "batch_norm":
            return self.network.apply(trainable, obs), batch_stats
        return self.network.apply({**trainable, **batch_stats}, obs, train=True,
                                  mutable=["batch_stats"])

    def exploration_parameter(self, hyperparams, step):
        """epsilon at ``step`` env steps."""
        c = self.config
        return schedules.make_schedule(c.epsilon_schedule, hyperparams["epsilon_start"],
                                       hyperparams["epsilon_end"], c.epsilon_decay_steps)(step)

    def act(self, state: PQNState, hyperparams, key, obs, step):
        """Epsilon-greedy actions [batch] int32 and their behaviour probabilities [batch]."""
        q = self.q_values(state.params, obs)
        probs = jax.vmap(exploration.policy_probs, in_axes=(None, 0, None))(
            self.config.exploration, q, self.exploration_parameter(hyperparams, step))
        return jax.vmap(exploration.sample_action)(jax.random.split(key, obs.shape[0]), probs)

    def greedy(self, params, obs, key=None, hyperparams=None):
        """Greedy actions [batch] and their values max_a Q(obs, a) [batch]."""
        q = self.q_values(params, obs)
        actions = jnp.argmax(q, axis=-1).astype(jnp.int32)
        return actions, jnp.take_along_axis(q, actions[:, None], axis=-1)[:, 0]

    def targets(self, params, hyperparams, rollout):
        """Q(lambda) targets [T, N] of a rollout of T vector steps of N envs.

        ``rollout``: reward, discount, last ([T, N]; last: the episode ended at t,
        terminated or truncated) and next_obs ([T, N, *obs_shape], the PRE-reset
        observation after each step). The bootstrap value of step t is
        max_a Q(next_obs_t, a) with ``params`` (those that collected the rollout); the
        return is cut where ``last`` holds and at the rollout's last step.
        """
        steps, envs = rollout["reward"].shape
        flat = rollout["next_obs"].reshape((steps * envs,) + rollout["next_obs"].shape[2:])
        v_t = jnp.max(self.q_values(params, flat), axis=-1).reshape((steps, envs))
        returns = jax.vmap(multistep.lambda_returns, in_axes=(1, 1, 1, None, 1), out_axes=1)
        return returns(rollout["reward"] * hyperparams["reward_scale"], rollout["discount"],
                       v_t, hyperparams["td_lambda"], ~rollout["last"])

    def loss(self, trainable, hyperparams, batch, batch_stats=None):
        """Mean loss of Q(obs, action) against the targets of a minibatch (obs [B, ...],
        action [B], target [B]) in the learning forward pass, and (the TD errors [B], the
        other collections after the pass). ``trainable``: {"params": ...}."""
        q, batch_stats = self.learning_q_values(trainable, batch_stats or {}, batch["obs"])
        q_taken = jnp.take_along_axis(q, batch["action"][:, None], axis=-1)[:, 0]
        td = batch["target"] - q_taken
        return losses.td_loss(td, self.config.loss), (td, batch_stats)

    def update(self, state: PQNState, hyperparams, batch):
        """One gradient step on a minibatch (with batch_norm, the running averages move
        with it). Returns (new state, stats: {"loss", "abs_td"}, the minibatch's mean
        loss and mean |TD error|)."""
        trainable, batch_stats = split_variables(state.params)
        (loss, (td, batch_stats)), grads = jax.value_and_grad(self.loss, has_aux=True)(
            trainable, hyperparams, batch, batch_stats)
        updates, opt_state = self._optimizer(hyperparams).update(grads, state.opt_state,
                                                                 trainable)
        return PQNState({**optax.apply_updates(trainable, updates), **batch_stats},
                        opt_state), {"loss": loss, "abs_td": jnp.mean(jnp.abs(td))}

    def learning_rate(self, state: PQNState, hyperparams):
        """The step size of the next gradient step (``optimizers.current_rate``)."""
        return optimizers.current_rate(hyperparams, state.opt_state,
                                       self.config.learning_rate_decay, self.total_updates)

    def example_action(self):
        """One unbatched action."""
        return jnp.int32(0)

    def random_actions(self, key, n: int):
        """n actions drawn uniformly. Returns [n] int32."""
        return jax.random.randint(key, (n,), 0, self.num_actions)
