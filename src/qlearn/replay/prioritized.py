"""Proportional prioritised replay (Schaul et al. 2016) over the uniform ring buffer.

A slot i is drawn with probability P(i) = p_i / sum_k p_k, where the stored priority is
p_i = |delta_i|^alpha + eps (``priority``), and its update is weighted by the importance
weight w_i = (N P(i))^-beta / max_j w_j (max over the batch, so weights only scale
updates down; N, the number of sampleable slots, cancels in the ratio but is kept for
the reader). New transitions enter at the largest priority seen so far (1 before any
update), so each is replayed at least once soon after it is written.

Priorities live in a sum tree over P leaves (P = the next power of two >= the
capacity), stored level by level: leaf i holds p_i, every inner node the sum of its two
children, the root the total. Sampling descends from the root,
O(log N) per draw, stratified: draw j of a batch of B takes u uniform in
[j, j+1) * total / B (Schaul et al.'s segments). Setting leaves recomputes their
ancestors from their children, level by level (O(B log N) per update, and no drift:
every inner node is an exact sum of the stored leaves, in float32).

n-step windows. A window of n steps starting at slot i reads slots i + k*stride; its
priority is set only once all of them are written: the slot ``reach = (n-1) * stride``
writes back receives max priority when a new transition is added, the new slot gets 0
(it also removes an overwritten slot's old priority). So every slot with a priority
starts a fully written window, as ``uniform.sample_windows`` guarantees for its draws.
A writer that knows better than the maximum (Ape-X's actors, which compute each
window's TD error as it completes) gives the completed windows' priorities instead.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from qlearn.replay import uniform

PRIORITY_EPSILON = 1e-6  # eps of p = |delta|^alpha + eps: no stored window is never drawn


# ----- the sum tree -------------------------------------------------------------------------
@struct.dataclass
class SumTree:
    """levels[l]: float32 [2^l]; levels[0][0] is the total, levels[-1] the P leaves, and
    levels[l][k] = levels[l+1][2k] + levels[l+1][2k+1]. One array per level, so an update
    writes each level's array once (13x faster on a CPU than one array of 2P nodes, whose
    every level's write touched the whole array)."""

    levels: tuple

    @property
    def num_leaves(self) -> int:
        return self.levels[-1].shape[0]

    @property
    def depth(self) -> int:
        return len(self.levels) - 1

    def total(self):
        return self.levels[0][0]

    def leaves(self):
        return self.levels[-1]


def tree_init(capacity: int) -> SumTree:
    """A tree of zero priorities with at least ``capacity`` leaves (a power of two)."""
    depth = max(0, (capacity - 1).bit_length())
    return SumTree(tuple(jnp.zeros((1 << level,), jnp.float32) for level in range(depth + 1)))


def tree_set(tree: SumTree, index, values) -> SumTree:
    """Set leaves ``index`` [B] to ``values`` [B] and recompute their ancestors.

    Duplicate indices take one of their values; indices outside [0, num_leaves) are
    dropped."""
    levels = list(tree.levels)
    index = jnp.asarray(index, jnp.int32)
    kept = (index >= 0) & (index < tree.num_leaves)
    node = jnp.where(kept, index, tree.num_leaves)
    levels[-1] = levels[-1].at[node].set(jnp.asarray(values, jnp.float32), mode="drop")
    for level in range(tree.depth - 1, -1, -1):
        node = jnp.where(kept, node // 2, 1 << level)  # a dropped index stays out of range
        below = levels[level + 1]
        levels[level] = levels[level].at[node].set(below[2 * node] + below[2 * node + 1],
                                                   mode="drop")
    return SumTree(tuple(levels))


def tree_find(tree: SumTree, mass):
    """The leaf whose cumulative-sum interval holds ``mass`` [B] (in [0, total)).

    Descends left where mass < the left child's sum, else right minus it; a right child
    of zero sum (float rounding at an interval's end) is never entered. Returns [B] int32.
    """
    node = jnp.zeros(jnp.shape(mass), jnp.int32)
    for level in range(1, tree.depth + 1):
        left = tree.levels[level][2 * node]
        right = tree.levels[level][2 * node + 1]
        go_right = (mass >= left) & (right > 0)
        mass = jnp.where(go_right, mass - left, mass)
        node = 2 * node + go_right.astype(jnp.int32)
    return node


# ----- the buffer ---------------------------------------------------------------------------
@struct.dataclass
class PrioritizedBuffer:
    replay: uniform.ReplayBuffer
    tree: SumTree
    max_priority: jax.Array  # float32: the largest priority stored so far (1 at the start)
    num_added: jax.Array  # int32: transitions written since init
    reach: int = struct.field(pytree_node=False, default=0)  # (n - 1) * stride

    @property
    def capacity(self) -> int:
        return self.replay.capacity


def init(example: uniform.Transition, capacity: int, reach: int = 0) -> PrioritizedBuffer:
    """Empty buffer; ``reach``: slots from a window's start to its last step,
    (n_step - 1) * stride (0 for single transitions)."""
    if reach >= capacity:
        raise ValueError(f"windows reaching {reach} slots need a capacity above {capacity}")
    return PrioritizedBuffer(uniform.init(example, capacity), tree_init(capacity),
                             jnp.ones((), jnp.float32), jnp.zeros((), jnp.int32), reach)


def _prioritise_new(buffer: PrioritizedBuffer, replay, valid, count,
                    priorities=None) -> PrioritizedBuffer:
    """The tree after writing ``count`` transitions (rows of ``valid`` [B] in order).

    ``priorities`` [B] (None: all the maximum): row j's is the priority of the window
    that row j completes (the one starting ``reach`` slots back); NaN takes the maximum.
    Given priorities raise the running maximum."""
    capacity, reach = buffer.capacity, buffer.reach
    written = buffer.num_added + jnp.cumsum(valid.astype(jnp.int32)) - 1  # counts written
    drop = buffer.tree.num_leaves  # out-of-range index: dropped by tree_set
    tree = buffer.tree
    if reach > 0:  # new slots start windows not yet written whole
        tree = tree_set(tree, jnp.where(valid, written % capacity, drop),
                        jnp.zeros(valid.shape, jnp.float32))
    complete = written - reach  # the window starting there is now written whole
    ready = valid & (complete >= 0)
    new = jnp.broadcast_to(buffer.max_priority, valid.shape)
    max_priority = buffer.max_priority
    if priorities is not None:
        given = ready & jnp.isfinite(priorities)
        new = jnp.where(given, priorities, new)
        max_priority = jnp.maximum(max_priority, jnp.max(jnp.where(given, priorities, 0.0)))
    tree = tree_set(tree, jnp.where(ready, complete % capacity, drop), new)
    return buffer.replace(replay=replay, tree=tree, num_added=buffer.num_added + count,
                          max_priority=max_priority)


def add(buffer: PrioritizedBuffer, batch: uniform.Transition) -> PrioritizedBuffer:
    """``uniform.add`` of a batch [B], with priorities as in the module docstring."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    return _prioritise_new(buffer, uniform.add(buffer.replay, batch), jnp.ones((n,), bool), n)


def add_masked(buffer: PrioritizedBuffer, batch, valid, add_rows,
               priorities=None) -> PrioritizedBuffer:
    """Add the rows of ``batch`` where ``valid`` [B] holds with ``add_rows(replay, batch,
    valid)`` (the host loop's masked add) and prioritise them (``priorities``: as
    ``_prioritise_new``'s)."""
    count = jnp.sum(valid.astype(jnp.int32))
    return _prioritise_new(buffer, add_rows(buffer.replay, batch, valid), valid, count,
                           priorities)


def priority(errors, alpha):
    """p = |errors|^alpha + eps (``PRIORITY_EPSILON``) for [B] TD errors (or C51 losses)."""
    return jnp.abs(errors) ** alpha + PRIORITY_EPSILON


def importance_weights(probabilities, num_sampleable, beta):
    """w_i = (N P(i))^-beta / max_j w_j over the batch [B]."""
    weights = (num_sampleable * jnp.maximum(probabilities, jnp.finfo(jnp.float32).tiny)) ** (
        -beta)
    return weights / jnp.max(weights)


def sample_indices(buffer: PrioritizedBuffer, key, batch_size: int, beta):
    """Stratified proportional draws: (slots [B] int32, importance weights [B]).

    While no slot has a priority (fewer than ``reach`` + 1 transitions stored) the draws
    are uniform over the filled slots, with weights 1."""
    tree = buffer.tree
    total = tree.total()
    u = jax.random.uniform(key, (batch_size,))
    mass = (jnp.arange(batch_size) + u) * (total / batch_size)
    index = jnp.minimum(tree_find(tree, mass), buffer.capacity - 1)
    probabilities = tree.leaves()[index] / jnp.maximum(total, jnp.finfo(jnp.float32).tiny)
    num_sampleable = jnp.maximum(buffer.replay.size - buffer.reach, 1).astype(jnp.float32)
    weights = importance_weights(probabilities, num_sampleable, beta)
    fallback = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.replay.size, 1))
    empty = total <= 0
    return (jnp.where(empty, fallback, index).astype(jnp.int32),
            jnp.where(empty, 1.0, weights))


def sample_windows(buffer: PrioritizedBuffer, key, batch_size: int, length: int, stride: int,
                   beta) -> uniform.Window:
    """``batch_size`` windows of ``length`` steps (``uniform.sample_windows``'s layout),
    their start slots drawn proportionally to priority; the Window carries the start slots
    (``indices``) and the importance weights (``weights``) for ``update_priorities``."""
    start, weights = sample_indices(buffer, key, batch_size, beta)
    replay = buffer.replay
    steps = jnp.arange(length)
    index = (start[:, None] + stride * steps[None, :]) % buffer.capacity
    transitions = jax.tree_util.tree_map(lambda s: s[index], replay.storage)
    offset = (replay.position - 1 - start) % buffer.capacity  # slots from the newest
    written = stride * (steps[None, :] + 1) <= offset[:, None]  # step k+1 exists
    continues = written & jnp.logical_not(transitions.last)
    return uniform.Window(transitions, continues.at[:, -1].set(False), weights=weights,
                          indices=start)


def update_priorities(buffer: PrioritizedBuffer, indices, priorities) -> PrioritizedBuffer:
    """Store new priorities [B] (already |delta|^alpha + eps) at slots ``indices`` [B]
    and raise the running maximum."""
    priorities = jnp.asarray(priorities, jnp.float32)
    return buffer.replace(tree=tree_set(buffer.tree, indices, priorities),
                          max_priority=jnp.maximum(buffer.max_priority, jnp.max(priorities)))


def update_unless_rewritten(buffer: PrioritizedBuffer, indices, drawn_at,
                            priorities) -> PrioritizedBuffer:
    """``update_priorities`` for draws made earlier, when ``num_added`` was ``drawn_at``
    [B]: a slot written again since its draw holds another transition, so its update is
    dropped (an index < 0 is dropped too)."""
    since = buffer.num_added - jnp.asarray(drawn_at, jnp.int32)
    rewritten = (since >= buffer.capacity) | (
        jnp.mod(indices - drawn_at, buffer.capacity) < since)
    keep = (indices >= 0) & ~rewritten
    return update_priorities(buffer, jnp.where(keep, indices, -1),
                             jnp.where(keep, priorities, 0.0))


def is_prioritized(buffer: Any) -> bool:
    """Whether ``buffer`` holds priorities (a ``PrioritizedBuffer``, or the frame replay's
    ``qlearn.replay.prioritized_frames.PrioritizedFrameBuffer``): it has a ``tree`` and
    a ``max_priority``, which ``update_priorities`` sets."""
    return hasattr(buffer, "tree") and hasattr(buffer, "max_priority")
