"""Deep Q-network (Mnih et al. 2013; 2015) with Double DQN (van Hasselt et al. 2016), n-step
returns and their off-policy corrections (``qlearn.core.multistep``) as options, and
Rainbow's parts (Hessel et al. 2018), each an option composable with the others: dueling
heads, noisy nets (``qlearn.networks.heads``), prioritised replay
(``qlearn.replay.prioritized``) and C51 (``qlearn.core.distributional``).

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
from qlearn.core import distributional as categorical
from qlearn.core import exploration, losses, multistep, schedules, targets
from qlearn.errors import (check_bools, check_choices, check_ints, check_positive,
                           check_unit_interval, is_number, require)
from qlearn.networks.catalog import NETWORKS, check_norm, make_network
from qlearn.networks.heads import NOISE_STREAM, scale_noise_init
from qlearn.replay import prioritized, uniform


@dataclass(frozen=True)
class DQNConfig:
    """Every DQN option, each stated once. Counts are in environment steps.

    The defaults solve CartPole-v1 quickly on a CPU and END solved: many cheap
    environment steps (16 envs, see TrainConfig) and few gradient steps (one per 16 env
    steps), Double DQN, squared loss, LayerNorm, a large Adam step (5e-3) decaying linearly
    to 0 over the run, and a target copy every 200 env steps. They were chosen by a sweep
    on CartPole judged on the end of the run (benchmarks/defaults.py; the table is in the
    documentation's Benchmarks page, docs/benchmarks.md).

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
      dueling: dueling heads (Wang et al. 2016), Q = V + A - mean_a A.
      prioritized_replay: proportional prioritised replay (Schaul et al. 2016): windows
        drawn with probability proportional to |delta|^alpha + 1e-6 (C51: its
        cross-entropy), losses weighted by (N P)^-beta / max; new ones at max priority.
      priority_exponent: alpha >= 0 of the priorities (0: uniform).
      importance_exponent_start, importance_exponent_end: beta in [0, 1] of the
        importance weights, moved linearly from start to end over the run's env steps.
      distributional: C51 (Bellemare et al. 2017): a categorical return distribution on
        num_atoms atoms spanning [v_min, v_max], learnt by the cross-entropy to the
        projected (n-step, double) target; Q is its mean. The loss field is unused, and
        multi_step_correction must be "none".
      num_atoms: atoms of the distribution (>= 2).
      v_min, v_max: the support's ends (v_min < v_max).
      noisy_nets: factorised Gaussian noisy layers (Fortunato et al. 2018) instead of the
        network's dense layers, with noise drawn afresh for every forward pass when
        acting and learning (evaluation and the held-out max-Q use the mean weights).
        Combine with epsilon_start = epsilon_end = 0 for exploration by noise alone.
      noisy_sigma0: sigma0 > 0 of the noise's initial scale, sigma = sigma0/sqrt(fan_in).
    """

    hidden_sizes: tuple[int, ...] = (120, 84)
    network: str = "mlp"
    norm: str = "layer_norm"
    learning_rate: float = 5e-3
    learning_rate_decay: bool = True
    adam_eps: float = 1e-8
    gamma: float = 0.99
    batch_size: int = 128
    buffer_size: int = 20_000
    learning_starts: int = 2_048
    train_period: int = 16
    num_gradient_steps: int = 1
    target_update_period: int = 200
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
    dueling: bool = False
    prioritized_replay: bool = False
    priority_exponent: float = 0.6
    importance_exponent_start: float = 0.4
    importance_exponent_end: float = 1.0
    distributional: bool = False
    num_atoms: int = 51
    v_min: float = -10.0
    v_max: float = 10.0
    noisy_nets: bool = False
    noisy_sigma0: float = 0.5

    def validate(self) -> None:
        """Check every field; a bad one is a one-line ConfigError."""
        check_replay_agent(self)
        check_ints(self, ("n_step",))
        check_ints(self, ("num_atoms",), lowest=2)
        check_bools(self, ("double_q", "learning_rate_decay", "dueling", "prioritized_replay",
                           "distributional", "noisy_nets"))
        problem = check_norm(self.network, self.norm)
        require(problem is None, "norm", self.norm, problem or "")
        require(self.norm != "batch_norm", "norm", self.norm,
                "allowed for DQN: none, layer_norm (batch_norm is PQN's)")
        check_positive(self, ("temperature", "noisy_sigma0"))
        check_unit_interval(self, ("td_lambda", "target_epsilon", "importance_exponent_start",
                                   "importance_exponent_end"))
        require(is_number(self.priority_exponent) and self.priority_exponent >= 0,
                "priority_exponent", self.priority_exponent, "must be >= 0")
        require(is_number(self.v_min) and is_number(self.v_max) and self.v_min < self.v_max,
                "v_max", self.v_max, f"must be a number above v_min ({self.v_min})")
        require(not self.distributional or self.multi_step_correction == "none",
                "multi_step_correction", self.multi_step_correction,
                'must be "none" with distributional (C51 targets are uncorrected n-step)')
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
    noise_key: Any = None  # noisy_nets: the key of the learner's noise, split per update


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
        self.num_atoms = config.num_atoms if config.distributional else 1
        self.prioritized = config.prioritized_replay
        self.network = make_network(config.network, num_actions, config.hidden_sizes,
                                    config.norm, dueling=config.dueling,
                                    num_atoms=self.num_atoms, noisy=config.noisy_nets)

    def optimizer(self, hyperparams) -> optax.GradientTransformation:
        """Clipping, Adam and the (constant or linearly decaying) traced step size."""
        decay = self.config.learning_rate_decay and self.total_updates is not None
        return optimizers.make(hyperparams, "adam", decay, self.total_updates or 1)

    def init(self, key, example_obs, hyperparams) -> DQNState:
        """Fresh parameters (target = online) and optimiser state. example_obs: one obs."""
        if not self.config.noisy_nets:
            params = self.network.init(key, jnp.asarray(example_obs)[None])
            return DQNState(params, params, self.optimizer(hyperparams).init(params))
        key, noise_key = jax.random.split(key)
        params = scale_noise_init(self.network.init(key, jnp.asarray(example_obs)[None]),
                                  hyperparams["noisy_sigma0"])
        return DQNState(params, params, self.optimizer(hyperparams).init(params), noise_key)

    def outputs(self, params, obs, noise_key=None):
        """The network's output for obs [batch, ...]: Q-values [batch, num_actions], or
        with C51 logits [batch, num_actions, num_atoms]; noisy nets draw their noise from
        ``noise_key`` (None: the mean weights)."""
        if noise_key is None or not self.config.noisy_nets:
            return self.network.apply(params, obs)
        return self.network.apply(params, obs, rngs={NOISE_STREAM: noise_key})

    def atoms(self, hyperparams=None):
        """C51's support [num_atoms] (the config's v_min, v_max without hyperparams)."""
        source = self.config.__dict__ if hyperparams is None else hyperparams
        return categorical.support(source["v_min"], source["v_max"], self.num_atoms)

    def q_values(self, params, obs, noise_key=None, hyperparams=None):
        """obs: [batch, *obs_shape] -> [batch, num_actions] (C51: the distributions' means)."""
        out = self.outputs(params, obs, noise_key)
        if self.num_atoms == 1:
            return out
        return categorical.expected_values(out, self.atoms(hyperparams))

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

    def act(self, state: DQNState, hyperparams, key, obs, step):
        """Exploratory actions for a batch of observations (noisy nets: one noise draw
        from ``key`` for the batch).

        Returns:
          actions [batch] int32 and their behaviour probabilities [batch].
        """
        noise_key = None
        if self.config.noisy_nets:
            key, noise_key = jax.random.split(key)
        q = self.q_values(state.params, obs, noise_key, hyperparams)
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

    def sample(self, buffer, key, stride: int, beta=None) -> uniform.Window:
        """A batch of n_step windows from replay; stride: envs adding in lockstep. A
        prioritised buffer draws them by priority, with importance exponent ``beta``."""
        c = self.config
        if prioritized.is_prioritized(buffer):
            return prioritized.sample_windows(buffer, key, c.batch_size, c.n_step, stride, beta)
        return uniform.sample_windows(buffer, key, c.batch_size, c.n_step, stride)

    def _next_values(self, params, target_params, hyperparams, next_obs, keys):
        """Target-network outputs at the flattened next states and the target policy
        pi [B*n, A] (epsilon-greedy on the online network with double_q)."""
        out_t = self.outputs(target_params, next_obs, keys[0])
        q_t = out_t if self.num_atoms == 1 else categorical.expected_values(
            out_t, self.atoms(hyperparams))
        selector = (self.q_values(params, next_obs, keys[1], hyperparams)
                    if self.config.double_q else q_t)
        pi_t = jax.vmap(exploration.epsilon_greedy_probs, in_axes=(0, None))(
            selector, hyperparams["target_epsilon"])
        return out_t, q_t, pi_t

    def targets(self, params, target_params, hyperparams, window: uniform.Window,
                keys=(None, None)):
        """Multi-step targets for a batch of windows [batch, n, ...] (C51: the projected
        target distributions [batch, num_atoms]).

        The target network values the next states; the target policy is epsilon-greedy
        (``target_epsilon``, 0 = greedy) with respect to the online network (double_q) or
        the target network. With n = 1 and a greedy target policy this is
        r + discount * max_a Q_target(s', a), or with double_q
        r + discount * Q_target(s', argmax_a Q_online(s', a)). ``keys``: the noise of
        the target and the online network's forward passes (noisy nets).
        """
        batch = window.transitions
        n = batch.reward.shape[1]
        flat_next = batch.next_obs.reshape((-1,) + batch.next_obs.shape[2:])
        out_t, q_t, pi_t = self._next_values(params, target_params, hyperparams, flat_next,
                                             keys)
        if self.num_atoms > 1:  # the bootstrap distribution sum_a pi(a) p(s', a)
            probs_t = jnp.einsum("ba,bak->bk", pi_t, jax.nn.softmax(out_t, axis=-1))
            probs_t = probs_t.reshape((-1, n, self.num_atoms))
            return jax.vmap(categorical.n_step_target, in_axes=(0, 0, 0, 0, None))(
                batch.reward, batch.discount, probs_t, window.continues,
                self.atoms(hyperparams))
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

    def loss(self, params, target_params, hyperparams, window: uniform.Window,
             keys=(None, None, None)):
        """Mean loss of a batch of windows (weighted by prioritised replay's importance
        weights) and the per-window errors [batch] that set priorities: the TD errors of
        the first steps, or C51's cross-entropies. ``keys``: noise of the online
        forward, the target and the online selector (noisy nets)."""
        first = jax.tree_util.tree_map(lambda x: x[:, 0], window.transitions)
        out = self.outputs(params, first.obs, keys[0])
        y = self.targets(params, target_params, hyperparams, window, keys[1:])
        if self.num_atoms > 1:
            logits = jnp.take_along_axis(out, first.action[:, None, None], axis=1)[:, 0]
            errors = categorical.cross_entropy(y, logits)
            weights = 1.0 if window.weights is None else window.weights
            return jnp.mean(weights * errors), errors
        td = jax.vmap(targets.td_error)(out, first.action, y)
        return losses.td_loss(td, self.config.loss, window.weights), td

    def update_with_priorities(self, state: DQNState, hyperparams, batch: uniform.Window):
        """One gradient step. Returns (new state, loss, priorities [batch]
        |error|^alpha + eps of the windows, for ``prioritized.update_priorities``)."""
        keys, noise_key = (None, None, None), state.noise_key
        if self.config.noisy_nets:
            noise_key, *keys = jax.random.split(state.noise_key, 4)
        (loss, errors), grads = jax.value_and_grad(self.loss, has_aux=True)(
            state.params, state.target_params, hyperparams, batch, tuple(keys)
        )
        updates, opt_state = self.optimizer(hyperparams).update(grads, state.opt_state,
                                                                state.params)
        params = optax.apply_updates(state.params, updates)
        new_state = DQNState(params, state.target_params, opt_state, noise_key)
        priorities = prioritized.priority(jax.lax.stop_gradient(errors),
                                          hyperparams["priority_exponent"])
        return new_state, loss, priorities

    def update(self, state: DQNState, hyperparams, batch: uniform.Window):
        """One gradient step on a batch of windows. Returns (new state, loss)."""
        state, loss, _ = self.update_with_priorities(state, hyperparams, batch)
        return state, loss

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
        hyperparams unused, but C51 takes its support from hyperparams when given). Noisy
        nets act with their mean weights here."""
        q = self.q_values(params, obs, None, hyperparams)
        actions = jnp.argmax(q, axis=-1).astype(jnp.int32)
        return actions, jnp.take_along_axis(q, actions[:, None], axis=-1)[:, 0]
