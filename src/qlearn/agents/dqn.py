"""Deep Q-network (Mnih et al. 2013; 2015) with Double DQN (van Hasselt et al. 2016), n-step
returns and their off-policy corrections (``qlearn.core.multistep``) as options, and
Rainbow's parts (Hessel et al. 2018), each an option composable with the others: dueling
heads, noisy nets (``qlearn.networks.heads``), prioritised replay
(``qlearn.replay.prioritized``). What the network's head means is a strategy
(``qlearn.core.value_heads``): scalar Q-values, C51's categorical distributions, or the
quantiles of QR-DQN and IQN (``qlearn.agents.quantile_configs``); the agent composes it
with double Q, n-step windows and prioritised replay.

Pure functions over an explicit state; the loops in ``qlearn.loops`` drive them. Float
hyperparameters (learning rate, gamma, tau, epsilon, ...) are passed at call time as a
``hyperparams`` dict of arrays, never baked into the compiled program, so a vmap over
them is a sweep without recompiling. Shapes and counts come from the frozen config
(``DQNConfig``, defined in ``qlearn.agents.configs`` and re-exported here).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from qlearn.agents import optimizers
from qlearn.agents.configs import DQNConfig
from qlearn.core.hyperparams import traced_floats
from qlearn.core import exploration, schedules, value_heads
from qlearn.core.value_heads import ACT, ONLINE, SELECT, TARGET
from qlearn.networks.catalog import make_network
from qlearn.networks.heads import NOISE_STREAM, scale_noise_init
from qlearn.replay import prioritized, uniform


def hyperparams(config: DQNConfig) -> dict[str, jax.Array]:
    """The traced float hyperparameters of ``config`` as float32 scalars."""
    return traced_floats(config)


@struct.dataclass
class DQNState:
    params: Any
    target_params: Any
    opt_state: Any
    # the learner's randomness, split per update: noisy nets' noise or IQN's fractions
    noise_key: Any = None


class DQN:
    """DQN's pure functions for a given config and number of actions.

    ``total_updates``: gradient steps of the run (the step-size decay's length; None: a
    constant step size); ``total_steps``: its env steps, over which the importance
    exponent beta of prioritised replay is annealed (a loop that does not say ends it at
    once, at importance_exponent_end)."""

    def __init__(self, config: DQNConfig, num_actions: int, total_updates: int | None = None,
                 total_steps: int = 1):
        self.config = config
        self.num_actions = num_actions
        self.total_updates = total_updates  # the step-size decay's length
        self.total_steps = max(1, int(total_steps))
        self.head = value_heads.make(config)
        self.prioritized = config.prioritized_replay
        extra = ({"embedding_dim": config.quantile_embedding_dim} if self.head.sampled
                 else {})
        self.network = make_network(config.network, num_actions, config.hidden_sizes,
                                    config.norm, dueling=config.dueling,
                                    num_atoms=self.head.size, noisy=config.noisy_nets,
                                    **extra)

    @classmethod
    def for_space(cls, config: DQNConfig, space, total_updates=None, total_steps=1):
        """The agent for an env's discrete action space (``qlearn.agents.registry``)."""
        return cls(config, space.num_actions, total_updates, total_steps)

    @property
    def _keyed(self) -> bool:
        """Whether the learner carries a key (noisy nets' noise, IQN's fractions)."""
        return self.config.noisy_nets or self.head.sampled

    def optimizer(self, hyperparams) -> optax.GradientTransformation:
        """Clipping, the config's optimiser and the (constant or linearly decaying) traced
        step size."""
        decay = self.config.learning_rate_decay and self.total_updates is not None
        return optimizers.make(hyperparams, self.config.optimizer, decay,
                               self.total_updates or 1)

    def init(self, key, example_obs, hyperparams) -> DQNState:
        """Fresh parameters (target = online) and optimiser state. example_obs: one obs."""
        obs = jnp.asarray(example_obs)[None]
        if not self._keyed:
            params = self.network.init(key, obs)
            return DQNState(params, params, self.optimizer(hyperparams).init(params))
        key, noise_key = jax.random.split(key)
        params = self.network.init(key, obs, **self._fraction_args(
            self.head.fractions(None, 1, ONLINE)))
        if self.config.noisy_nets:
            params = scale_noise_init(params, hyperparams["noisy_sigma0"])
        return DQNState(params, params, self.optimizer(hyperparams).init(params), noise_key)

    @staticmethod
    def _fraction_args(fractions) -> dict:
        return {} if fractions is None else {"fractions": fractions}

    def outputs(self, params, obs, noise_key=None, fractions=None):
        """The network's output for obs [batch, ...]: Q-values [batch, num_actions], or
        [batch, num_actions, K] per action (C51's logits, QR-DQN's quantiles, IQN's
        quantiles at ``fractions`` [batch, K]); noisy nets draw their noise from
        ``noise_key`` (None: the mean weights)."""
        extra = self._fraction_args(fractions)
        if noise_key is None or not self.config.noisy_nets:
            return self.network.apply(params, obs, **extra)
        return self.network.apply(params, obs, rngs={NOISE_STREAM: noise_key}, **extra)

    def atoms(self, hyperparams=None):
        """C51's support [num_atoms] (the config's v_min, v_max without hyperparams)."""
        return self.head.atoms(hyperparams)

    def q_values(self, params, obs, noise_key=None, hyperparams=None, fractions=None):
        """obs: [batch, *obs_shape] -> [batch, num_actions]: the head's Q (C51 and the
        quantile heads: the distributions' means; IQN at ``fractions``, by default the
        greedy ones)."""
        if fractions is None and self.head.sampled:
            fractions = self.head.fractions(None, obs.shape[0], value_heads.GREEDY,
                                            hyperparams)
        return self.head.q_values(self.outputs(params, obs, noise_key, fractions),
                                  hyperparams)

    def exploration_parameter(self, hyperparams, step):
        """epsilon at ``step`` env steps (or the temperature for Boltzmann)."""
        c = self.config
        if c.exploration == "boltzmann":
            return hyperparams["temperature"]
        return schedules.make_schedule(
            c.epsilon_schedule, hyperparams["epsilon_start"], hyperparams["epsilon_end"],
            c.epsilon_decay_steps
        )(step)

    def importance_exponent(self, hyperparams, step):
        """Prioritised replay's beta at ``step`` env steps: linear from start to end over
        the run's ``total_steps``."""
        return schedules.linear(hyperparams["importance_exponent_start"],
                                hyperparams["importance_exponent_end"], self.total_steps)(step)

    def _acting_values(self, state: DQNState, hyperparams, key, obs):
        """(the key left for the action draws, Q of the batch; noisy nets: one noise draw
        from ``key`` for the batch; IQN: K sampled, risk-distorted fractions per obs)."""
        noise_key = fractions = None
        if self.config.noisy_nets:
            key, noise_key = jax.random.split(key)
        if self.head.sampled:
            key, fraction_key = jax.random.split(key)
            fractions = self.head.fractions(fraction_key, obs.shape[0], ACT, hyperparams)
        return key, self.q_values(state.params, obs, noise_key, hyperparams, fractions)

    def act(self, state: DQNState, hyperparams, key, obs, step):
        """Exploratory actions for a batch of observations (noisy nets: one noise draw
        from ``key`` for the batch).

        Returns:
          actions [batch] int32 and their behaviour probabilities [batch].
        """
        key, q = self._acting_values(state, hyperparams, key, obs)
        parameter = self.exploration_parameter(hyperparams, step)
        probs = jax.vmap(exploration.policy_probs, in_axes=(None, 0, None))(
            self.config.exploration, q, parameter
        )
        keys = jax.random.split(key, obs.shape[0])
        actions, action_probs = jax.vmap(exploration.sample_action)(keys, probs)
        return actions, action_probs

    def act_with_option(self, state: DQNState, hyperparams, key, obs, step, option):
        """``act`` for ez_greedy, which carries an option per observation's env.

        Args:
          option: (held actions [batch] int32, steps left [batch] int32; 0: none).
        Returns:
          actions [batch] int32, their probabilities given the options, the new options.
        """
        key, q = self._acting_values(state, hyperparams, key, obs)
        actions, probs, left = jax.vmap(
            exploration.ez_greedy_step, in_axes=(0, 0, 0, 0, None, None, None))(
            jax.random.split(key, obs.shape[0]), q, option[0], option[1],
            self.exploration_parameter(hyperparams, step), hyperparams["ez_exponent"],
            self.config.ez_max_duration)
        return actions, probs, (actions, left)

    def greedy_actions(self, params, obs):
        """argmax_a Q(obs, a) for a batch of observations (lowest index on ties)."""
        return jnp.argmax(self.q_values(params, obs), axis=-1).astype(jnp.int32)

    def sample(self, buffer, key, stride: int, beta=None) -> uniform.Window:
        """A batch of n_step windows from replay; stride: envs adding in lockstep. A
        prioritised buffer draws them by priority, with importance exponent ``beta``."""
        c = self.config
        if prioritized.is_prioritized(buffer):
            return prioritized.sample_windows(buffer, key, c.batch_size, c.n_step, stride, beta)
        return uniform.sample_windows(buffer, key, c.batch_size, c.n_step, stride)

    def _next_values(self, params, target_params, hyperparams, next_obs, keys,
                     fraction_keys=(None, None)):
        """Target-network outputs at the flattened next states, their Q and the target
        policy pi [B*n, A] (epsilon-greedy on the online network with double_q)."""
        size = next_obs.shape[0]
        out_t = self.outputs(target_params, next_obs, keys[0],
                             self.head.fractions(fraction_keys[0], size, TARGET))
        q_t = self.head.q_values(out_t, hyperparams)
        selector = (self.q_values(params, next_obs, keys[1], hyperparams,
                                  self.head.fractions(fraction_keys[1], size, SELECT))
                    if self.config.double_q else q_t)
        pi_t = jax.vmap(exploration.epsilon_greedy_probs, in_axes=(0, None))(
            selector, hyperparams["target_epsilon"])
        return out_t, q_t, pi_t

    def targets(self, params, target_params, hyperparams, window: uniform.Window,
                keys=(None, None), fraction_keys=(None, None)):
        """Multi-step targets for a batch of windows [batch, n, ...] (C51: the projected
        target distributions [batch, num_atoms]).

        The target network values the next states; the target policy is epsilon-greedy
        (``target_epsilon``, 0 = greedy) with respect to the online network (double_q) or
        the target network. With n = 1 and a greedy target policy this is
        r + discount * max_a Q_target(s', a), or with double_q
        r + discount * Q_target(s', argmax_a Q_online(s', a)); the head turns it into its
        kind of target (``qlearn.core.value_heads``). ``keys``: the noise of the target
        and the online network's forward passes (noisy nets); ``fraction_keys``: their
        fractions (IQN; None: the midpoints).
        """
        batch = window.transitions
        flat_next = batch.next_obs.reshape((-1,) + batch.next_obs.shape[2:])
        out_t, q_t, pi_t = self._next_values(params, target_params, hyperparams, flat_next,
                                             keys, fraction_keys)
        return self.head.targets(batch, window.continues, out_t, q_t, pi_t, hyperparams,
                                 self.config.multi_step_correction)

    def loss(self, params, target_params, hyperparams, window: uniform.Window,
             keys=(None, None, None), fraction_keys=(None, None, None)):
        """Mean loss of a batch of windows (weighted by prioritised replay's importance
        weights) and the per-window errors [batch] that set priorities: the TD errors of
        the first steps, or the distributional heads' losses. ``keys``: noise of the
        online forward, the target and the online selector (noisy nets);
        ``fraction_keys``: their fractions (IQN)."""
        loss, (errors, _) = self._loss_and_abs_td(params, target_params, hyperparams, window,
                                                  keys, fraction_keys)
        return loss, errors

    def _loss_and_abs_td(self, params, target_params, hyperparams, window, keys,
                         fraction_keys):
        """``loss``, with the batch's mean |TD error| (``value_heads``' ``abs_td``) beside
        the per-window errors: (loss, (errors [batch], mean |TD error|))."""
        first = jax.tree_util.tree_map(lambda x: x[:, 0], window.transitions)
        fractions = self.head.fractions(fraction_keys[0], first.obs.shape[0], ONLINE)
        out = self.outputs(params, first.obs, keys[0], fractions)
        y = self.targets(params, target_params, hyperparams, window, keys[1:],
                         fraction_keys[1:])
        loss, errors = self.head.loss(out, first.action, y, fractions, hyperparams,
                                      self.config.loss, window.weights)
        abs_td = jnp.mean(self.head.abs_td(out, first.action, y, hyperparams))
        return loss, (errors, jax.lax.stop_gradient(abs_td))

    def update_with_priorities(self, state: DQNState, hyperparams, batch: uniform.Window):
        """One gradient step. Returns (new state, stats: {"loss", "abs_td"} (the batch's
        mean loss and mean |TD error|), priorities [batch] |error|^alpha + eps of the
        windows, for ``prioritized.update_priorities``)."""
        keys, fraction_keys, noise_key = (None, None, None), (None, None, None), state.noise_key
        if self.config.noisy_nets:
            noise_key, *keys = jax.random.split(state.noise_key, 4)
        elif self.head.sampled:  # IQN (noisy nets are refused with it)
            noise_key, *fraction_keys = jax.random.split(state.noise_key, 4)
        (loss, (errors, abs_td)), grads = jax.value_and_grad(self._loss_and_abs_td,
                                                             has_aux=True)(
            state.params, state.target_params, hyperparams, batch, tuple(keys),
            tuple(fraction_keys)
        )
        updates, opt_state = self.optimizer(hyperparams).update(grads, state.opt_state,
                                                                state.params)
        params = optax.apply_updates(state.params, updates)
        new_state = DQNState(params, state.target_params, opt_state, noise_key)
        priorities = prioritized.priority(jax.lax.stop_gradient(errors),
                                          hyperparams["priority_exponent"])
        return new_state, {"loss": loss, "abs_td": abs_td}, priorities

    def update(self, state: DQNState, hyperparams, batch: uniform.Window):
        """One gradient step on a batch of windows. Returns (new state, stats:
        {"loss", "abs_td"})."""
        state, stats, _ = self.update_with_priorities(state, hyperparams, batch)
        return state, stats

    def learning_rate(self, state: DQNState, hyperparams):
        """The step size of the next gradient step (``optimizers.current_rate``)."""
        decay = self.config.learning_rate_decay and self.total_updates is not None
        return optimizers.current_rate(hyperparams, state.opt_state, decay,
                                       self.total_updates or 1)

    def update_target(self, state: DQNState, hyperparams) -> DQNState:
        """target <- tau * online + (1 - tau) * target (tau = 1: hard copy)."""
        target = optax.incremental_update(state.params, state.target_params, hyperparams["tau"])
        return state.replace(target_params=target)

    # ----- the rest of the agent interface of qlearn.loops (shared with QT-Opt) --------
    def example_action(self):
        """One unbatched action, shaped as replay stores it."""
        return jnp.int32(0)

    def random_actions(self, key, n: int):
        """n actions drawn uniformly. Returns [n] int32."""
        return jax.random.randint(key, (n,), 0, self.num_actions)

    def greedy(self, params, obs, key=None, hyperparams=None):
        """Greedy actions [batch] and their values max_a Q(obs, a) [batch] (key unused;
        C51 takes its support from hyperparams when given). Noisy nets act with their
        mean weights here, IQN with its K midpoint fractions (deterministic)."""
        q = self.q_values(params, obs, None, hyperparams)
        actions = jnp.argmax(q, axis=-1).astype(jnp.int32)
        return actions, jnp.take_along_axis(q, actions[:, None], axis=-1)[:, 0]
