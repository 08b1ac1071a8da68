"""The Q-networks a DQNConfig can name, by its ``network`` field."""

from __future__ import annotations

from typing import Sequence

from qlearn.networks.cnn import MinAtarQNetwork, NatureQNetwork
from qlearn.networks.choices import NETWORKS
from qlearn.networks.mlp import MLPQNetwork


def make_network(name: str, num_actions: int, hidden_sizes: Sequence[int], norm: str = "none",
                 **head):
    """The Flax module for ``name`` (one of NETWORKS). ``hidden_sizes`` is used by "mlp"
    only; the CNNs have their papers' fixed layers. ``norm`` (``NORMS``): "layer_norm"
    for the MLP and the MinAtar CNN. ``head``: Rainbow's options of every network
    (dueling, num_atoms, noisy; ``qlearn.networks.heads``)."""
    if name == "mlp":
        return MLPQNetwork(num_actions=num_actions, hidden_sizes=tuple(hidden_sizes), norm=norm,
                           **head)
    if name == "minatar_cnn":
        return MinAtarQNetwork(num_actions=num_actions, norm=norm, **head)
    if name == "nature_cnn":
        return NatureQNetwork(num_actions=num_actions, **head)
    raise ValueError(f"unknown network {name!r}; allowed: {', '.join(NETWORKS)}")


def check_observation(name: str, shape) -> str | None:
    """Why network ``name`` cannot take observations of ``shape`` (None if it can)."""
    if name == "minatar_cnn" and len(shape) != 3:
        return f"needs [height, width, channels] observations, not shape {tuple(shape)}"
    if name == "nature_cnn" and (len(shape) != 3 or min(shape[1:]) < 36):
        return f"needs [stack, height, width] frames of at least 36x36, not shape {tuple(shape)}"
    return None

