"""Multi-layer perceptron Q-network: observation -> one value per action."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp


class MLPQNetwork(nn.Module):
    """ReLU MLP. Observations are flattened, so image-like inputs (MinAtar) work too.

    Attributes:
      num_actions: size of the output.
      hidden_sizes: widths of the hidden layers.
    """

    num_actions: int
    hidden_sizes: Sequence[int] = (128, 128)

    @nn.compact
    def __call__(self, obs):
        """obs: [batch, *obs_shape] -> [batch, num_actions]."""
        x = jnp.reshape(obs, (obs.shape[0], -1)).astype(jnp.float32)
        for width in self.hidden_sizes:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.num_actions)(x)
