"""The agents' configs, one frozen dataclass per algorithm that validates itself, and the
algorithms by name. Nothing here imports JAX: ``qlearn --help`` and ``qlearn train
--help`` list every field as a flag without loading it. Each algorithm's functions live
in its own module (``qlearn.agents.dqn``, ``qt_opt``, ``pqn``), which re-exports its
config; the algorithms' rows are ``qlearn.agents.algorithms`` and
``qlearn.agents.registry`` builds the agent of a config."""

from __future__ import annotations

import math
from dataclasses import dataclass

from qlearn.agents import refusals
from qlearn.agents.checks import check_learner, check_replay_agent
from qlearn.core.choices import CORRECTIONS, EXPLORATIONS
from qlearn.errors import (check_bools, check_choices, check_ints,
                           check_positive, check_unit_interval, is_number, require)
from qlearn.networks.choices import NETWORKS, check_norm

OPTIMIZERS = ("adam", "radam", "rmsprop")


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
      learning_rate: the optimiser's step size (> 0).
      learning_rate_decay: decay the step size linearly to 0 over the run's gradient
        steps (the run's length is fixed when it starts; a longer run is a new run).
      optimizer: "adam", "radam" or "rmsprop" (centered, as the DQN papers' and Young &
        Tian's MinAtar agents; see ``qlearn.agents.optimizers``).
      adam_eps: the optimiser's epsilon (> 0).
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
        "epsilon_greedy_mixture" to reproduce a paper's setting. "ez_greedy"
        (epsilon-z-greedy, Dabney et al. 2021; jax_native loop only): with probability
        eps a uniform random action held for n ~ zeta(ez_exponent) steps (at most
        ez_max_duration), else greedy; needs multi_step_correction "none".
      epsilon_start: epsilon at env step 0, in [0, 1].
      epsilon_end: epsilon after epsilon_decay_steps env steps, in [0, 1].
      epsilon_decay_steps: env steps over which epsilon moves from start to end (>= 1).
      epsilon_schedule: "linear", "exponential" or "constant" (epsilon_start throughout).
      temperature: Boltzmann temperature (> 0), used when exploration is "boltzmann".
      ez_exponent: the exponent mu > 1 of ez_greedy's durations, P(n) ~ n^-mu (2: the
        paper's).
      ez_max_duration: the longest ez_greedy option in env steps (1 to 10,000).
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
      importance_exponent_start: beta in [0, 1] of the importance weights at the start
        of the run.
      importance_exponent_end: beta in [0, 1] at the end; beta moves linearly from start
        to end over the run's env steps.
      distributional: C51 (Bellemare et al. 2017): a categorical return distribution on
        num_atoms atoms spanning [v_min, v_max], learnt by the cross-entropy to the
        projected (n-step, double) target; Q is its mean. The loss field is unused, and
        multi_step_correction must be "none".
      num_atoms: atoms of the distribution (>= 2).
      v_min: the lowest atom of the support (< v_max).
      v_max: the highest atom of the support (> v_min).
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
    optimizer: str = "adam"
    adam_eps: float = 1e-8
    gamma: float = 0.99
    batch_size: int = 128
    buffer_size: int = 20_000
    learning_starts: int = 1_000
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
    epsilon_decay_steps: int = 10_000
    epsilon_schedule: str = "linear"
    temperature: float = 1.0
    ez_exponent: float = 2.0
    ez_max_duration: int = 100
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
        check_ints(self, ("ez_max_duration",), highest=10_000)  # one logit per duration
        check_ints(self, ("num_atoms",), lowest=2)
        check_choices(self, {"optimizer": OPTIMIZERS})
        check_bools(self, ("double_q", "learning_rate_decay", "dueling", "prioritized_replay",
                           "distributional", "noisy_nets"))
        problem = check_norm(self.network, self.norm)
        require(problem is None, "norm", self.norm, problem or "")
        check_positive(self, ("temperature", "noisy_sigma0"))
        check_unit_interval(self, ("td_lambda", "target_epsilon", "importance_exponent_start",
                                   "importance_exponent_end"))
        require(is_number(self.priority_exponent) and self.priority_exponent >= 0,
                "priority_exponent", self.priority_exponent, "must be >= 0")
        require(is_number(self.v_min) and is_number(self.v_max) and self.v_min < self.v_max,
                "v_max", self.v_max, f"must be a number above v_min ({self.v_min})")
        require(is_number(self.ez_exponent) and self.ez_exponent > 1, "ez_exponent",
                self.ez_exponent, "must be a number > 1")
        require(is_number(self.max_importance_ratio) and self.max_importance_ratio > 0,
                "max_importance_ratio", self.max_importance_ratio,
                "must be > 0 (inf: no truncation)")
        refusals.check(self)
        check_choices(self, {"exploration": EXPLORATIONS, "network": NETWORKS,
                             "multi_step_correction": CORRECTIONS})

    @property
    def value_head(self) -> str:
        """What the network's head means (``qlearn.core.value_heads``): "scalar" Q-values,
        or C51's "categorical" distributions when ``distributional``."""
        return "categorical" if self.distributional else "scalar"


@dataclass(frozen=True)
class QTOptConfig:
    """Every QT-Opt option, each stated once. Counts are in environment steps.

    The defaults are tuned for Pendulum-v1 on a CPU (see benchmarks/qt_opt.py).

    Attributes:
      hidden_sizes: widths of each critic's hidden layers.
      learning_rate: Adam step size (> 0).
      adam_eps: Adam's epsilon (> 0).
      gamma: discount factor in [0, 1].
      batch_size: transitions per gradient step (>= 1).
      buffer_size: replay capacity in transitions (>= batch_size).
      learning_starts: env steps collected before the first gradient step (>= 0).
      train_period: env steps between gradient phases (>= 1).
      num_gradient_steps: gradient steps per train_period (>= 1).
      target_update_period: env steps between target updates (>= 1).
      tau: target <- tau * online + (1 - tau) * target, in (0, 1] (Polyak averaging).
      loss: "huber" or "squared".
      max_grad_norm: global-norm gradient clipping threshold (> 0; inf disables).
      epsilon_start: probability of a uniform random action at env step 0, in [0, 1].
      epsilon_end: that probability after epsilon_decay_steps env steps, in [0, 1].
      epsilon_decay_steps: env steps from start to end (>= 1).
      epsilon_schedule: "linear", "exponential" or "constant".
      noise_std: standard deviation of the Gaussian exploration noise around the CEM
        action, as a fraction of each dimension's half-range (high - low) / 2 (>= 0).
      cem_num_samples: CEM samples per state per iteration (>= cem_num_elites).
      cem_num_elites: CEM elites refitted to (>= 1).
      cem_num_iterations: CEM iterations (>= 1).
      cem_init_std: initial CEM standard deviation as a fraction of the half-range
        (> 0); the initial mean is the centre of the box.
    """

    hidden_sizes: tuple[int, ...] = (64, 64)
    learning_rate: float = 1e-3
    adam_eps: float = 1e-8
    gamma: float = 0.99
    batch_size: int = 128
    buffer_size: int = 100_000
    learning_starts: int = 1_000
    train_period: int = 4
    num_gradient_steps: int = 1
    target_update_period: int = 4
    tau: float = 0.02
    loss: str = "squared"
    max_grad_norm: float = 10.0
    epsilon_start: float = 1.0
    epsilon_end: float = 0.0
    epsilon_decay_steps: int = 1_000
    epsilon_schedule: str = "linear"
    noise_std: float = 0.1
    cem_num_samples: int = 64
    cem_num_elites: int = 6
    cem_num_iterations: int = 2
    cem_init_std: float = 1.0

    def validate(self) -> None:
        """Check every field; a bad one is a one-line ConfigError."""
        check_replay_agent(self)
        check_ints(self, ("cem_num_samples", "cem_num_elites", "cem_num_iterations"))
        require(self.cem_num_samples >= self.cem_num_elites, "cem_num_samples",
                self.cem_num_samples, f"must be >= cem_num_elites ({self.cem_num_elites})")
        require(is_number(self.noise_std) and 0 <= self.noise_std < math.inf, "noise_std",
                self.noise_std, "must be a finite number >= 0")
        check_positive(self, ("cem_init_std",))

    # ``qlearn.agents.algorithms.ReplayOptions`` of QT-Opt, which are not options here:
    # MLP critics on flat observations, one-step targets, uniform replay, epsilon-uniform
    # exploration around CEM's action.
    network = property(lambda self: "mlp")
    norm = property(lambda self: "none")
    exploration = property(lambda self: "epsilon_gaussian")
    n_step = property(lambda self: 1)
    prioritized_replay = property(lambda self: False)


@dataclass(frozen=True)
class PQNConfig:
    """Every PQN option, each stated once. Counts are in environment steps.

    The defaults are purejaxql's CartPole settings (pqn_cartpole.yaml): 32 envs (set in
    TrainConfig) x 64 steps per update, 4 epochs x 16 minibatches, lambda 0.95, RAdam
    with lr 1e-4 decaying linearly to 0, LayerNorm MLP 256-256, rewards scaled by 0.1,
    epsilon 1 -> 0.2 over the first 20% of the run (100k of 500k steps).

    Attributes:
      hidden_sizes: widths of the MLP's hidden layers.
      network: "mlp" or "minatar_cnn" (``qlearn.networks.catalog``).
      norm: "layer_norm" (PQN's), "batch_norm" (purejaxql's other option: the learning
        forward pass normalises by its minibatch's statistics and updates running
        averages, which acting, the targets and evaluation use) or "none".
      learning_rate: the optimiser's step size (> 0).
      learning_rate_decay: decay the step size linearly to 0 over the run's updates.
      optimizer: "radam" (purejaxql's), "adam" or "rmsprop" (as DQNConfig's).
      adam_eps: the optimiser's epsilon (> 0).
      max_grad_norm: global-norm gradient clipping threshold (> 0; inf disables).
      gamma: discount factor in [0, 1].
      td_lambda: lambda of the Q(lambda) targets, in [0, 1] (0: one-step Q-learning).
      rollout_steps: vector steps per rollout (>= 1); an update collects
        num_envs x rollout_steps env steps.
      num_epochs: passes over each rollout (>= 1).
      num_minibatches: minibatches per pass (>= 1; divides num_envs x rollout_steps).
      exploration: "epsilon_greedy" or "epsilon_greedy_mixture" (PQN's: uniform w.p.
        eps), see ``qlearn.core.exploration``.
      epsilon_start: epsilon at env step 0, in [0, 1].
      epsilon_end: epsilon after epsilon_decay_steps env steps, in [0, 1].
      epsilon_decay_steps: env steps over which epsilon moves from start to end (>= 1).
      epsilon_schedule: "linear", "exponential" or "constant".
      reward_scale: rewards are multiplied by this for learning (> 0); returns are
        reported unscaled.
      loss: "squared" (PQN's) or "huber".
    """

    hidden_sizes: tuple[int, ...] = (256, 256)
    network: str = "mlp"
    norm: str = "layer_norm"
    learning_rate: float = 1e-4
    learning_rate_decay: bool = True
    optimizer: str = "radam"
    adam_eps: float = 1e-8
    max_grad_norm: float = 10.0
    gamma: float = 0.99
    td_lambda: float = 0.95
    rollout_steps: int = 64
    num_epochs: int = 4
    num_minibatches: int = 16
    exploration: str = "epsilon_greedy_mixture"
    epsilon_start: float = 1.0
    epsilon_end: float = 0.2
    epsilon_decay_steps: int = 100_000
    epsilon_schedule: str = "linear"
    reward_scale: float = 0.1
    loss: str = "squared"

    def validate(self) -> None:
        """Check every field; a bad one is a one-line ConfigError."""
        check_ints(self, ("rollout_steps", "num_epochs", "num_minibatches"))
        check_learner(self)
        check_choices(self, {"network": NETWORKS[:2], "optimizer": OPTIMIZERS,
                             "exploration": ("epsilon_greedy", "epsilon_greedy_mixture")})
        problem = check_norm(self.network, self.norm)
        require(problem is None, "norm", self.norm, problem or "")
        check_bools(self, ("learning_rate_decay",))
        check_positive(self, ("reward_scale",))
        check_unit_interval(self, ("td_lambda",))

    # ``qlearn.agents.algorithms.RolloutOptions``: PQN learns from its first rollout on.
    learning_starts = property(lambda self: 0)

