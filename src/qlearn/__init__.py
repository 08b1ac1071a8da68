"""qlearn: Q-learning from the Bellman equation to deep Q-networks, on JAX.

The names below are loaded on first use (so that ``import qlearn`` and the ``qlearn``
command start without importing JAX; the command catches Ctrl-C from its first line).
"""

from __future__ import annotations

import importlib

from qlearn._version import __version__  # noqa: F401

_EXPORTS = {"ConfigError": "qlearn.errors", "StopTraining": "qlearn.errors", "DQNConfig": "qlearn.agents.configs",
            "PQNConfig": "qlearn.agents.configs", "QTOptConfig": "qlearn.agents.configs",
            "QRDQNConfig": "qlearn.agents.quantile_configs",
            "IQNConfig": "qlearn.agents.quantile_configs",
            "ALGORITHMS": "qlearn.agents.algorithms",
            "SweepResult": "qlearn.api", "TrainResult": "qlearn.api",
            "evaluate": "qlearn.api", "load": "qlearn.api", "resume": "qlearn.api",
            "sweep": "qlearn.api", "train": "qlearn.api",
            "make_trainer": "qlearn.loops.jax_native", "TrainConfig": "qlearn.loops.train_config"}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:  # a submodule (qlearn.api, ...), as an eager import gave it
        try:
            return importlib.import_module(f"qlearn.{name}")
        except ModuleNotFoundError:
            raise AttributeError(f"module 'qlearn' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
