"""Uniform ring buffer of transitions, as a pytree.

A transition holds ``obs``, ``action``, ``reward``, ``discount`` (0 at termination, gamma
otherwise), ``next_obs`` (the PRE-reset next observation), ``action_prob`` (the
behaviour policy's probability of the action, for off-policy corrections) and ``last``
(the episode ended here, by termination or truncation). Capacity is static; the write
position and fill level are traced, so the buffer lives inside ``lax.scan`` and vmaps
over seeds.

Layout: slot = (number of transitions written before) mod capacity. A loop that adds one
transition per parallel environment per step, always in the same env order, therefore
finds the next step of the same environment ``stride = num_envs`` slots further on, also
across the wrap-around; ``sample_windows`` uses this to read n consecutive steps.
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
    last: Any


@struct.dataclass
class Window:
    """Consecutive steps of one environment: transitions [..., n, ...] and continues [..., n].

    continues[k] is True when step k+1 is in the window and belongs to the same episode
    as step k (False at the last step, after ``last`` and where the data runs out).
    Prioritised replay (``qlearn.replay.prioritized``) adds the importance ``weights``
    [...] and the start slots ``indices`` [...]; uniform sampling leaves them None.
    """

    transitions: Transition
    continues: Any
    weights: Any = None
    indices: Any = None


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


def sample_windows(buffer: ReplayBuffer, key, batch_size: int, length: int,
                   stride: int) -> Window:
    """Draw ``batch_size`` windows of ``length`` consecutive steps of one environment.

    A window starts at a uniformly drawn slot among those whose ``length - 1`` following
    steps have been written (any filled slot while the buffer holds no such slot; those
    windows are cut where the data ends); step k of it is
    ``stride * k`` slots later (see the module docstring). Windows are never cut by the
    data's end once enough is stored; ``continues`` marks where an episode ends inside one,
    so no target reads across two episodes. With length 1 this is uniform sampling of
    single transitions.

    Args:
      buffer: a buffer holding at least one transition.
      key: PRNG key.
      batch_size: windows to draw.
      length: steps per window (n >= 1).
      stride: slots between consecutive steps of one environment (the number of
        environments adding in lockstep).
    Returns:
      a Window with leaves [batch_size, length, ...].
    """
    size = jnp.maximum(buffer.size, 1)
    # Offset of the start from the newest slot: at least (length - 1) * stride once the
    # buffer holds more than that, so the whole window is written; before, any filled slot.
    reach = (length - 1) * stride
    newest_first = jnp.where(size > reach, reach, 0)
    offset = jax.random.randint(key, (batch_size,), newest_first, size)
    start = buffer.position - 1 - offset
    steps = jnp.arange(length)
    index = (start[:, None] + stride * steps[None, :]) % buffer.capacity
    transitions = jax.tree_util.tree_map(lambda s: s[index], buffer.storage)
    written = stride * (steps[None, :] + 1) <= offset[:, None]  # step k+1 exists
    continues = written & jnp.logical_not(transitions.last)
    return Window(transitions, continues.at[:, -1].set(False))
