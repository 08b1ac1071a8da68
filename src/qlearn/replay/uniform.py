"""Uniform ring buffer of transitions, as a pytree.

A transition holds ``obs``, ``action``, ``reward``, ``discount`` (0 at termination, gamma
otherwise), ``next_obs`` (the PRE-reset next observation) and ``action_prob`` (the
behaviour policy's probability of the action, for off-policy corrections). Capacity is
static; the write position and fill level are traced, so the buffer lives inside
``lax.scan`` and vmaps over seeds.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    obs: Any
    action: Any
    reward: Any
    discount: Any
    next_obs: Any
    action_prob: Any


@struct.dataclass
class ReplayBuffer:
    storage: Transition  # every leaf has leading dimension ``capacity``
    position: jax.Array  # int32 index of the next write
    size: jax.Array  # int32 number of filled slots (<= capacity)

    @property
    def capacity(self) -> int:
        return jax.tree_util.tree_leaves(self.storage)[0].shape[0]


def init(example: Transition, capacity: int) -> ReplayBuffer:
    """Empty buffer shaped like one unbatched ``example`` transition, holding ``capacity``."""
    storage = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return ReplayBuffer(storage, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Write a batch of transitions (leading dim n <= capacity), overwriting the oldest."""
    capacity = buffer.capacity
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} transitions to a buffer of capacity {capacity}")
    index = (buffer.position + jnp.arange(n)) % capacity
    storage = jax.tree_util.tree_map(lambda s, x: s.at[index].set(x), buffer.storage, batch)
    return ReplayBuffer(
        storage,
        ((buffer.position + n) % capacity).astype(jnp.int32),
        jnp.minimum(buffer.size + n, capacity).astype(jnp.int32),
    )


def sample(buffer: ReplayBuffer, key, batch_size: int) -> Transition:
    """Draw ``batch_size`` transitions uniformly, with replacement, from the filled slots.

    The buffer must hold at least one transition (the loop only samples after
    ``learning_starts``).
    """
    index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree_util.tree_map(lambda s: s[index], buffer.storage)
