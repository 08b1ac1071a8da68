"""Deep Q-network (Mnih et al. 2013; 2015) with Double DQN (van Hasselt et al. 2016), n-step
returns and their off-policy corrections (``qlearn.core.multistep``) as options.

Pure functions over an explicit state; the loops in ``qlearn.loops`` drive them. Float
hyperparameters (learning rate, gamma, tau, epsilon, ...) are passed at call time as a
``hyperparams`` dict of arrays, never baked into the compiled program, so a vmap over
them is a sweep without recompiling. Shapes and counts come from the frozen config.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from qlearn.agents import optimizers
from qlearn.agents.checks import check_replay_agent
from qlearn.core.hyperparams import traced_floats
from qlearn.core import exploration, losses, multistep, schedules, targets
from qlearn.errors import (check_bools, check_choices, check_ints, check_positive,
                           check_unit_interval, is_number, require)
from qlearn.networks.catalog import NETWORKS, check_norm, make_network
from qlearn.replay import uniform


@dataclass(frozen=True)
class DQNConfig:
    """Every DQN option, each stated once. Counts are in environment steps.

    The defaults solve CartPole-v1 quickly on a CPU: many cheap environment steps (16
    envs, see TrainConfig) and few gradient steps (one per 16 env steps), Double DQN,
    squared loss and a large Adam step. They were chosen by a sweep on CartPole; see the
    documentation's Benchmarks page (docs/benchmarks.md).

    Attributes:
      hidden_sizes: widths of the MLP's hidden layers.
      norm: "none" or "layer_norm" (LayerNorm after each hidden affine map of the MLP
        or the MinAtar CNN, as PQN's network).
      network: "mlp" (hidden_sizes, on flattened observations), "minatar_cnn" (Young &
        Tian 2019) or "nature_cnn" (Mnih et al. 2015); see ``qlearn.networks.catalog``.
      learning_rate: Adam step size (> 0).
      learning_rate_decay: decay the step size linearly to 0 over the run's gradient
        steps (the run's length is fixed when it starts; a longer run is a new run).
      adam_eps: Adam's epsilon (> 0).
      gamma: discount factor in [0, 1].
      batch_size: transitions per gradient step (>= 1).
      buffer_size: replay capacity in transitions (>= batch_size).
      learning_starts: env steps collected before the first gradient step (>= 0).
      train_period: env steps between collections' gradient phases (>= 1).
      num_gradient_steps: gradient steps per train_period (K; >= 1).
      target_update_period: env steps between target updates (>= 1).
      tau: target update target <- tau * online + (1 - tau) * target, in (0, 1];
        1 is the periodic hard copy of Mnih et al., < 1 is Polyak averaging.
      double_q: online network selects the next action, target network evaluates it.
      loss: "huber" or "squared".
      max_grad_norm: global-norm gradient clipping threshold (> 0; inf disables).
      exploration: "epsilon_greedy" (greedy w.p. 1-eps, each other action eps/(|A|-1)),
        "epsilon_greedy_mixture" (uniform over all actions w.p. eps: greedy
        1-eps+eps/|A|, the form of Sutton & Barto 5.4, the DQN paper and rlax) or
        "boltzmann". The two greedy forms agree at eps_mixture = eps |A|/(|A|-1), so a
        paper's epsilon explores slightly more under "epsilon_greedy"; use
        "epsilon_greedy_mixture" to reproduce a paper's setting.
      epsilon_start, epsilon_end: exploration schedule end points in [0, 1].
      epsilon_decay_steps: env steps over which epsilon moves from start to end (>= 1).
      epsilon_schedule: "linear", "exponential" or "constant" (epsilon_start throughout).
      temperature: Boltzmann temperature (> 0), used when exploration is "boltzmann".
      n_step: transitions per target (n >= 1): windows of n consecutive steps of one
        environment are replayed, cut at episode ends.
      multi_step_correction: how the n-step target treats replayed actions that the
        target policy would not take: "none" (uncorrected n-step return, Rainbow),
        "importance_sampling", "tree_backup", "retrace", "peng_q_lambda" or
        "watkins_q_lambda" (see ``qlearn.core.multistep``). Irrelevant when n_step is 1.
      td_lambda: lambda in [0, 1] of the corrections (unused by "none").
      target_epsilon: the target policy pi is epsilon-greedy (qlearn's form: greedy
        1-eps, each other action eps/(|A|-1)) with this epsilon in [0, 1] with respect to
        the online network (double_q) or the target network; 0 is the greedy policy of
        Q-learning. Every target, peng_q_lambda's included, bootstraps from
        E_pi Q_target(s', .), which is the max-bootstrap max_a Q_target(s', a) (double_q:
        Q_target(s', argmax_a Q_online(s', a))) only at 0. With a greedy target policy
        retrace, tree_backup and watkins_q_lambda give the same target.
      max_importance_ratio: truncation of pi/mu for "importance_sampling" (> 0; inf: none).
    """

    hidden_sizes: tuple[int, ...] = (120, 84)
    network: str = "mlp"
    norm: str = "none"
    learning_rate: float = 1e-2
    learning_rate_decay: bool = False
    adam_eps: float = 1e-8
    gamma: float = 0.99
    batch_size: int = 128
    buffer_size: int = 20_000
    learning_starts: int = 2_048
    train_period: int = 16
    num_gradient_steps: int = 1
    target_update_period: int = 400
    tau: float = 1.0
    double_q: bool = True
    loss: str = "squared"
    max_grad_norm: float = 10.0
    exploration: str = "epsilon_greedy"
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_decay_steps: int = 40_000
    epsilon_schedule: str = "linear"
    temperature: float = 1.0
    n_step: int = 1
    multi_step_correction: str = "none"
    td_lambda: float = 0.9
    target_epsilon: float = 0.0
    max_importance_ratio: float = float("inf")

    def validate(self) -> None:
        """Check every field; a bad one is a one-line ConfigError."""
        check_replay_agent(self)
        check_ints(self, ("n_step",))
        check_bools(self, ("double_q", "learning_rate_decay"))
        problem = check_norm(self.network, self.norm)
        require(problem is None, "norm", self.norm, problem or "")
        check_positive(self, ("temperature",))
        check_unit_interval(self, ("td_lambda", "target_epsilon"))
        require(is_number(self.max_importance_ratio) and self.max_importance_ratio > 0,
                "max_importance_ratio", self.max_importance_ratio,
                "must be > 0 (inf: no truncation)")
        check_choices(self, {"exploration": exploration.EXPLORATIONS, "network": NETWORKS,
                             "multi_step_correction": multistep.CORRECTIONS})


def hyperparams(config: DQNConfig) -> dict[str, jax.Array]:
    """The traced float hyperparameters of ``config`` as float32 scalars."""
    return traced_floats(config)


@struct.dataclass
class DQNState:
    params: Any
    target_params: Any
    opt_state: Any


class DQN:
    """DQN's pure functions for a given config and number of actions."""

    def __init__(self, config: DQNConfig, num_actions: int, total_updates: int = 1):
        self.config = config
        self.num_actions = num_actions
        self.total_updates = total_updates  # the step-size decay's length
        self.network = make_network(config.network, num_actions, config.hidden_sizes,
                                    config.norm)

    def optimizer(self, hyperparams) -> optax.GradientTransformation:
        """Clipping, Adam and the (constant or linearly decaying) traced step size."""
        return optimizers.make(hyperparams, "adam", self.config.learning_rate_decay,
                               self.total_updates)

    def init(self, key, example_obs, hyperparams) -> DQNState:
        """Fresh parameters (target = online) and optimiser state. example_obs: one obs."""
        params = self.network.init(key, jnp.asarray(example_obs)[None])
        return DQNState(params, params, self.optimizer(hyperparams).init(params))

    def q_values(self, params, obs):
        """obs: [batch, *obs_shape] -> [batch, num_actions]."""
        return self.network.apply(params, obs)

    def exploration_parameter(self, hyperparams, step):
        """epsilon at ``step`` env steps (or the temperature for Boltzmann)."""
        c = self.config
        if c.exploration == "boltzmann":
            return hyperparams["temperature"]
        return schedules.make_schedule(
            c.epsilon_schedule, hyperparams["epsilon_start"], hyperparams["epsilon_end"],
            c.epsilon_decay_steps
        )(step)

    def act(self, state: DQNState, hyperparams, key, obs, step):
        """Exploratory actions for a batch of observations.

        Returns:
          actions [batch] int32 and their behaviour probabilities [batch].
        """
        q = self.q_values(state.params, obs)
        parameter = self.exploration_parameter(hyperparams, step)
        probs = jax.vmap(exploration.policy_probs, in_axes=(None, 0, None))(
            self.config.exploration, q, parameter
        )
        keys = jax.random.split(key, obs.shape[0])
        actions, action_probs = jax.vmap(exploration.sample_action)(keys, probs)
        return actions, action_probs

    def greedy_actions(self, params, obs):
        """argmax_a Q(obs, a) for a batch of observations (lowest index on ties)."""
        return jnp.argmax(self.q_values(params, obs), axis=-1).astype(jnp.int32)

    def sample(self, buffer: uniform.ReplayBuffer, key, stride: int) -> uniform.Window:
        """A batch of n_step windows from replay; stride: envs adding in lockstep."""
        return uniform.sample_windows(buffer, key, self.config.batch_size, self.config.n_step,
                                      stride)

    def targets(self, params, target_params, hyperparams, window: uniform.Window):
        """Multi-step targets for a batch of windows [batch, n, ...].

        The target network values the next states; the target policy is epsilon-greedy
        (``target_epsilon``, 0 = greedy) with respect to the online network (double_q) or
        the target network. With n = 1 and a greedy target policy this is
        r + discount * max_a Q_target(s', a), or with double_q
        r + discount * Q_target(s', argmax_a Q_online(s', a)).
        """
        batch = window.transitions
        n = batch.reward.shape[1]
        flat_next = batch.next_obs.reshape((-1,) + batch.next_obs.shape[2:])
        q_t = self.q_values(target_params, flat_next)
        selector = self.q_values(params, flat_next) if self.config.double_q else q_t
        pi_t = jax.vmap(exploration.epsilon_greedy_probs, in_axes=(0, None))(
            selector, hyperparams["target_epsilon"])
        unflatten = lambda x: x.reshape((-1, n, self.num_actions))
        # The action taken at s'_k is a_{k+1}; the last step has none (its trace is unused).
        actions_next = jnp.concatenate(
            [batch.action[:, 1:], jnp.zeros_like(batch.action[:, :1])], axis=1)
        mu_next = jnp.concatenate(
            [batch.action_prob[:, 1:], jnp.ones_like(batch.action_prob[:, :1])], axis=1)
        correction = self.config.multi_step_correction

        def one(r, discount, q, pi, a, mu, continues):
            return multistep.corrected_return(correction, r, discount, q, pi, a, mu, continues,
                                              hyperparams["td_lambda"],
                                              hyperparams["max_importance_ratio"])

        return jax.vmap(one)(batch.reward, batch.discount, unflatten(q_t), unflatten(pi_t),
                             actions_next, mu_next, window.continues)

    def loss(self, params, target_params, hyperparams, window: uniform.Window):
        """Mean TD loss of a batch of windows and the TD errors [batch] of their first steps."""
        first = jax.tree_util.tree_map(lambda x: x[:, 0], window.transitions)
        q_tm1 = self.q_values(params, first.obs)
        y = self.targets(params, target_params, hyperparams, window)
        td = jax.vmap(targets.td_error)(q_tm1, first.action, y)
        return losses.td_loss(td, self.config.loss), td

    def update(self, state: DQNState, hyperparams, batch: uniform.Window):
        """One gradient step on a batch of windows. Returns (new state, loss)."""
        (loss, _), grads = jax.value_and_grad(self.loss, has_aux=True)(
            state.params, state.target_params, hyperparams, batch
        )
        updates, opt_state = self.optimizer(hyperparams).update(grads, state.opt_state,
                                                                state.params)
        params = optax.apply_updates(state.params, updates)
        return DQNState(params, state.target_params, opt_state), loss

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
        """Greedy actions [batch] and their values max_a Q(obs, a) [batch] (key and
        hyperparams unused)."""
        q = self.q_values(params, obs)
        actions = jnp.argmax(q, axis=-1).astype(jnp.int32)
        return actions, jnp.take_along_axis(q, actions[:, None], axis=-1)[:, 0]
