"""How Ape-X's learner and replay shards draw a batch from several sources (an actor's
buffers in a shard, the shards at the learner): each slot picks a source in proportion to
its weight (its size, or its priority total with prioritised replay), and a prioritised
draw is weighted by its probability over all sources. Used by
``qlearn.distributed.apex`` and ``qlearn.distributed.apex_workers``."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qlearn.replay import prioritized


def pick_sources(weights, key, shape):
    """For each slot of ``shape`` a source s drawn with probability weights[s] / sum."""
    if weights.shape[0] == 1:
        return jnp.zeros(shape, jnp.int32)
    logits = jnp.where(weights > 0, jnp.log(jnp.where(weights > 0, weights, 1.0)), -jnp.inf)
    return jax.random.categorical(key, logits, shape=shape).astype(jnp.int32)


def take_sources(stacked, source):
    """[S, M, B, ...] -> [M, B, ...]: slot (m, b) from source ``source[m, b]``."""
    m, b = source.shape
    rows, cols = jnp.arange(m)[:, None], jnp.arange(b)[None, :]
    return jax.tree_util.tree_map(lambda x: x[source, rows, cols], stacked)


def choose_sources(stacked, weights, key):
    """Per slot of [S, M, B, ...] pick source s with probability weights[s] / sum (the
    sources' sizes, or priority totals); -> [M, B, ...]."""
    leaf = jax.tree_util.tree_leaves(stacked)[0]
    return take_sources(stacked, pick_sources(weights, key, leaf.shape[1:3]))


def global_importance_weights(priority, totals, sizes, beta):
    """Importance weights [M, B] of windows drawn from several shards by priority: a
    window's probability is its ``priority`` over the sum of the shards' ``totals``, N is
    the sum of their ``sizes``; (N P)^-beta over each batch's maximum."""
    probabilities = priority / jnp.maximum(jnp.sum(totals), jnp.finfo(jnp.float32).tiny)
    return jax.vmap(prioritized.importance_weights, in_axes=(0, None, None))(
        probabilities, jnp.maximum(jnp.sum(sizes), 1.0), beta)
