"""The checks the deep agents' configs share, used by their ``validate`` methods:
``check_learner`` for every one (DQN, QT-Opt, PQN), ``check_replay_agent`` for those that
learn from replay with a target network (DQN, QT-Opt). The agent interface itself is
``qlearn.loops.interfaces.Agent``."""

from __future__ import annotations

from qlearn.core.choices import LOSSES, SCHEDULES
from qlearn.errors import (check_choices, check_ints, check_positive, check_unit_interval,
                           is_int, is_number, require)


def check_learner(config) -> None:
    """The network, optimiser, discount, loss and epsilon-schedule fields every deep
    agent config has; one-line ConfigError naming the field, the value and what is
    allowed."""
    check_ints(config, ("epsilon_decay_steps",))
    sizes = config.hidden_sizes
    require(isinstance(sizes, (tuple, list)) and len(sizes) >= 1
            and all(is_int(width) and width >= 1 for width in sizes),
            "hidden_sizes", sizes, "must be one or more integers >= 1")
    check_positive(config, ("learning_rate", "adam_eps"))
    require(is_number(config.max_grad_norm) and config.max_grad_norm > 0, "max_grad_norm",
            config.max_grad_norm, "must be > 0 (inf disables clipping)")
    check_unit_interval(config, ("gamma", "epsilon_start", "epsilon_end"))
    check_choices(config, {"loss": LOSSES, "epsilon_schedule": SCHEDULES})
    if config.epsilon_schedule == "exponential":
        for name in ("epsilon_end", "epsilon_start"):
            require(getattr(config, name) > 0, name, getattr(config, name),
                    "must be > 0 for an exponential schedule")


def check_replay_agent(config) -> None:
    """``check_learner`` and the replay and target-network fields (DQN, QT-Opt)."""
    check_ints(config, ("batch_size", "buffer_size", "train_period", "num_gradient_steps",
                        "target_update_period"))
    check_ints(config, ("learning_starts",), lowest=0)
    check_learner(config)
    require(config.buffer_size >= config.batch_size, "buffer_size", config.buffer_size,
            f"must be >= batch_size ({config.batch_size})")
    require(is_number(config.tau) and 0.0 < config.tau <= 1.0, "tau", config.tau,
            "must be in (0, 1]")
