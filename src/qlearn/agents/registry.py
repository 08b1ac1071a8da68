"""The algorithms by name: config class (``qlearn.agents.configs``, re-exported here),
traced hyperparameters and the one ``build_agent`` every loop uses."""

from __future__ import annotations

import numpy as np

from qlearn.agents import dqn, pqn, qt_opt
from qlearn.agents.configs import ALGOS, algo_name, config_class  # noqa: F401 (re-exported)
from qlearn.core.hyperparams import traced_floats
from qlearn.envs.spaces import ActionSpace
from qlearn.errors import ConfigError

def traced_hyperparams(config) -> dict:
    """The traced float hyperparameters of any algorithm's config: every float field as a
    float32 scalar (``qlearn.core.hyperparams.traced_floats``)."""
    return traced_floats(config)


def build_agent(config, space: ActionSpace, env_label, total_updates: int | None = None,
                total_steps: int = 1):
    """The agent (``qlearn.loops.interfaces.Agent``) of ``config`` for an env's action
    space; a one-line ConfigError naming the env when the kinds do not match (DQN and PQN
    need discrete actions, QT-Opt a bounded 1-D box). ``total_updates``: gradient steps
    of the whole run (the length of the step-size decay of PQN and DQN; None where
    nothing trains); ``total_steps``: its env steps (DQN's prioritised-replay beta
    schedule)."""
    if isinstance(config, qt_opt.QTOptConfig):
        if space.kind == "other":
            raise ConfigError("env", env_label, "has an action space that is neither discrete "
                              "nor a box; QT-Opt needs continuous (box) actions")
        if space.kind != "box":
            raise ConfigError("env", env_label, "has a discrete action space; QT-Opt needs "
                              "continuous (box) actions")
        if len(space.shape) != 1 or not (np.all(np.isfinite(space.low))
                                        and np.all(np.isfinite(space.high))):
            raise ConfigError("env", env_label, f"has a box action space of shape "
                              f"{space.shape} with bounds [{space.low}, {space.high}]; "
                              f"QT-Opt needs a 1-D box with finite bounds")
        return qt_opt.QTOpt(config, space.low, space.high)
    name = "PQN" if isinstance(config, pqn.PQNConfig) else "DQN"
    if space.kind != "discrete":
        raise ConfigError("env", env_label, f"has a continuous action space; {name} needs "
                          f"discrete actions")
    if isinstance(config, pqn.PQNConfig):
        return pqn.PQN(config, space.num_actions, total_updates or 1)
    return dqn.DQN(config, space.num_actions, total_updates, total_steps)
