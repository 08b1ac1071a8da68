"""The algorithms, one registry row each, and the option protocols the loops read.

A row (``Algorithm``) says everything the rest of qlearn needs to know about an
algorithm without importing it: its name and title, its config class, where its agent
class lives (imported only when an agent is built), where its data comes from, which
actions it takes, which loops and data sources it supports, its CLI group and the run
settings its defaults need. The loops, the driver, Ape-X, preflight and the CLI read the
row (``algorithm_of(config)``) and the protocols below; they never guess a kind from a
config's or an agent's attributes. Nothing here imports JAX.

Adding an algorithm family is a config class, an agent class and one row here (see the
guide's "Adding an algorithm"); adding a value head to DQN is a strategy in
``qlearn.core.value_heads`` and the config option that picks it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from qlearn.agents.configs import DQNConfig, PQNConfig, QTOptConfig
from qlearn.agents.quantile_configs import IQNConfig, QRDQNConfig
from qlearn.errors import ConfigError

REPLAY, ROLLOUT = "replay", "rollout"
DISCRETE, CONTINUOUS = "discrete", "continuous"


class LearnerOptions(Protocol):
    """The fields of every deep agent's config that a loop or the driver may read."""

    gamma: float
    learning_starts: int  # env steps before the first gradient step (0 for PQN)
    network: str  # a name of ``qlearn.networks.choices.NETWORKS``
    norm: str
    exploration: str  # "ez_greedy" needs the JAX-native loop


class ReplayOptions(LearnerOptions, Protocol):
    """What a loop, Ape-X and preflight read of a replay agent's config (DQN, QR-DQN,
    IQN, QT-Opt)."""

    batch_size: int
    buffer_size: int
    train_period: int
    num_gradient_steps: int
    target_update_period: int
    n_step: int  # 1 where the targets are one-step (QT-Opt)
    prioritized_replay: bool


class RolloutOptions(LearnerOptions, Protocol):
    """What a loop reads of an on-policy agent's config (PQN)."""

    rollout_steps: int
    num_epochs: int
    num_minibatches: int


@dataclass(frozen=True)
class Algorithm:
    """One algorithm, as every part of qlearn sees it.

    Attributes:
      name: the ``--algo`` name and config.json's "algo".
      title: the name in figures, tables and help ("QR-DQN").
      summary: one line for ``--help``, ``qlearn presets`` and the docs.
      config_class: the frozen config dataclass (it validates itself).
      agent: "module:Class" of the agent (``qlearn.loops.interfaces.Agent``).
      data: "replay" (``ReplayOptions``) or "rollout" (``RolloutOptions``).
      actions: "discrete" or "continuous" (a bounded 1-D box).
      offline: can learn from a fixed dataset (``--offline``).
      host_loop: runs on Gymnasium envs (the host loop, and Ape-X for discrete actions).
      cli_group: the ``--help`` group of the config's fields that ``help_groups`` does
        not place.
      help_groups: ``--help`` group title -> the config fields shown under it.
      train_defaults: the TrainConfig values this algorithm's defaults are meant with
        (for instance PQN's 32 envs), applied under presets and explicit options.
    """

    name: str
    title: str
    summary: str
    config_class: type
    agent: str
    data: str = REPLAY
    actions: str = DISCRETE
    offline: bool = True
    host_loop: bool = True
    cli_group: str = ""
    help_groups: dict = field(default_factory=dict)
    train_defaults: dict = field(default_factory=dict)

    @property
    def replay(self) -> bool:
        return self.data == REPLAY

    def agent_class(self) -> type:
        """The agent class (imports its module, and so JAX)."""
        import importlib

        module, name = self.agent.split(":")
        return getattr(importlib.import_module(module), name)


# DQN's fields by the part of the algorithm they set (QR-DQN and IQN share them).
DQN_HELP_GROUPS = {
    "network": ("hidden_sizes", "network", "norm"),
    "optimisation": ("learning_rate", "learning_rate_decay", "optimizer", "adam_eps",
                     "max_grad_norm", "loss", "gamma", "batch_size", "train_period",
                     "num_gradient_steps"),
    "replay": ("buffer_size", "learning_starts"),
    "target network": ("target_update_period", "tau", "double_q"),
    "exploration": ("exploration", "epsilon_start", "epsilon_end", "epsilon_decay_steps",
                    "epsilon_schedule", "temperature", "ez_exponent", "ez_max_duration"),
    "multi-step returns": ("n_step", "multi_step_correction", "td_lambda", "target_epsilon",
                           "max_importance_ratio"),
    "Rainbow's parts": ("dueling", "prioritized_replay", "priority_exponent",
                        "importance_exponent_start", "importance_exponent_end",
                        "distributional", "num_atoms", "v_min", "v_max", "noisy_nets",
                        "noisy_sigma0"),
}

ALGORITHMS: dict[str, Algorithm] = {row.name: row for row in (
    Algorithm("dqn", "DQN", "deep Q-network with Double DQN, n-step returns and Rainbow's "
              "parts as options (discrete actions)", DQNConfig, "qlearn.agents.dqn:DQN",
              cli_group="DQN", help_groups=DQN_HELP_GROUPS),
    Algorithm("qr_dqn", "QR-DQN", "quantile-regression DQN (Dabney et al. 2018): a fixed "
              "set of return quantiles per action", QRDQNConfig, "qlearn.agents.dqn:DQN",
              cli_group="QR-DQN", help_groups=DQN_HELP_GROUPS),
    Algorithm("iqn", "IQN", "implicit quantile networks (Dabney et al. 2018): return "
              "quantiles at sampled fractions, optionally risk-sensitive", IQNConfig,
              "qlearn.agents.dqn:DQN", cli_group="IQN", help_groups=DQN_HELP_GROUPS),
    Algorithm("pqn", "PQN", "parallel Q-learning: lambda-returns from many envs, no replay "
              "or target network (discrete actions, gymnax envs)", PQNConfig,
              "qlearn.agents.pqn:PQN", data=ROLLOUT, offline=False, host_loop=False,
              cli_group="PQN", train_defaults=dict(num_envs=32, total_steps=500_000,
                                                   eval_period=10_000)),
    Algorithm("qt_opt", "QT-Opt", "Q-learning with continuous actions chosen by the "
              "cross-entropy method (box actions)", QTOptConfig, "qlearn.agents.qt_opt:QTOpt",
              actions=CONTINUOUS, cli_group="QT-Opt"),
)}

# The algorithms by config class (a config's row is found by its exact type).
_BY_CLASS = {row.config_class: row for row in ALGORITHMS.values()}


def algorithm(name: str) -> Algorithm:
    """The row of an algorithm name; a one-line ConfigError for an unknown one."""
    if name not in ALGORITHMS:
        raise ConfigError("algo", name, f"allowed: {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]


def algorithm_of(config) -> Algorithm:
    """The row of a config instance (by its exact class); ConfigError for another object."""
    row = _BY_CLASS.get(type(config))
    if row is None:
        raise ConfigError("config", type(config).__name__, "allowed: " + ", ".join(
            cls.__name__ for cls in _BY_CLASS))
    return row


def config_class(name: str) -> type:
    """The config class of an algorithm name; ConfigError for an unknown one."""
    return algorithm(name).config_class


def algo_name(config) -> str:
    """The name of the algorithm a config belongs to ("dqn", "qr_dqn", ...)."""
    return algorithm_of(config).name


def markdown() -> str:
    """The algorithms as the documentation's table shows them (``docs/make_tables.py``)."""
    lines = ["| `--algo` | algorithm | learns from | actions | loops | what it is |",
             "| --- | --- | --- | --- | --- | --- |"]
    for row in ALGORITHMS.values():
        loops = "jax_native, host, Ape-X" if row.host_loop else "jax_native"
        source = row.data + (", offline datasets" if row.offline else "")
        lines.append(f"| `{row.name}` | {row.title} | {source} | {row.actions} | {loops} | "
                     f"{row.summary} |")
    return "\n".join(lines) + "\n"


def is_config(value) -> bool:
    """Whether ``value`` is an instance of one of the algorithms' config classes."""
    return type(value) in _BY_CLASS
