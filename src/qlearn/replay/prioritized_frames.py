"""Proportional prioritised replay (Schaul et al. 2016) over the frame replay of
``qlearn.replay.frames`` (Atari: each frame stored once).

One sum tree (``qlearn.replay.prioritized``) has a leaf per slot, env e's slot s at leaf
e * slots + s. A slot gets its priority (the largest so far) once it is sampleable as
far as the writes go: a transition's slot when its next slot is written (at the next
write of that env, or at once when the episode ended and the final frame went to the
extra slot); an extra slot, and a slot just written that starts a transition whose next
slot is not, have priority 0. Draws are proportional to priority; a candidate that is
not sampleable for another reason (once the ring has wrapped, its 3 older frames
overwritten) is redrawn, up to ``frames.NUM_DRAWS`` times, which conditions the draw on
validity. Importance weights use the tree's probability of the slot that was drawn
(``prioritized.importance_weights``, N = the slots).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from qlearn.replay import frames, prioritized


@struct.dataclass
class PrioritizedFrameBuffer:
    frames: frames.FrameBuffer
    tree: prioritized.SumTree
    max_priority: jax.Array  # float32, 1 at the start


def init(frame_shape, capacity: int, num_envs: int) -> PrioritizedFrameBuffer:
    """Empty buffer (``frames.init``) and a tree of zero priorities over its slots."""
    buffer = frames.init(frame_shape, capacity, num_envs)
    return PrioritizedFrameBuffer(buffer, prioritized.tree_init(num_envs * buffer.num_slots),
                                  jnp.ones((), jnp.float32))


def add(buffer: PrioritizedFrameBuffer, frame, first, action, reward, discount, action_prob,
        last, episode_end, final_frame, valid) -> PrioritizedFrameBuffer:
    """``frames.add`` of one vector step (same arguments), with the priorities of the
    module docstring."""
    old = buffer.frames
    num_envs, slots = old.starts.shape
    new = frames.add(old, frame, first, action, reward, discount, action_prob, last,
                     episode_end, final_frame, valid)
    envs = jnp.arange(num_envs)
    here = old.position
    previous = (here - 1) % slots
    extra = valid & episode_end
    drop = buffer.tree.num_leaves
    leaf = lambda slot, where: jnp.where(where, envs * slots + slot, drop)
    # the previous slot's transition now has its next slot written
    ready = valid & (old.size > 0) & old.starts[envs, previous]
    tree = prioritized.tree_set(buffer.tree, leaf(previous, ready),
                                jnp.broadcast_to(buffer.max_priority, (num_envs,)))
    # this slot: sampleable now if the episode ended (its next slot is the extra one)
    tree = prioritized.tree_set(tree, leaf(here, valid),
                                jnp.where(extra, buffer.max_priority, 0.0))
    tree = prioritized.tree_set(tree, leaf((here + 1) % slots, extra),
                                jnp.zeros((num_envs,), jnp.float32))
    return buffer.replace(frames=new, tree=tree)


def sample(buffer: PrioritizedFrameBuffer, key, batch_size: int, stack_size: int,
           length: int, beta):
    """``frames.sample``'s (transitions, continues) drawn by priority, with the leaves
    drawn [batch] and their importance weights [batch]."""
    store = buffer.frames
    num_envs, slots = store.starts.shape
    tree = buffer.tree
    total = tree.total()
    mass = jax.random.uniform(key, (batch_size, frames.NUM_DRAWS)) * total
    leaves = jnp.minimum(prioritized.tree_find(tree, mass), num_envs * slots - 1)
    env, slot = leaves // slots, leaves % slots
    offset = (slot - (store.position[env] - store.size[env])) % slots
    env, slot, offset = frames.pick_sampleable(store, env, offset, stack_size)
    transitions, continues = frames.gather(store, env, slot, offset, stack_size, length)
    index = env * slots + slot
    probabilities = tree.leaves()[index] / jnp.maximum(total, jnp.finfo(jnp.float32).tiny)
    weights = prioritized.importance_weights(probabilities, float(num_envs * slots), beta)
    return transitions, continues, index, weights


def cut(buffer: PrioritizedFrameBuffer, final_frame):
    """``frames.cut`` (a resumed run): where an env's newest transition gets its final
    frame in an extra slot it becomes sampleable and takes the largest priority; the
    extra slot starts nothing and has priority 0. Returns (buffer, slots written per env)."""
    old = buffer.frames
    num_envs, slots = old.starts.shape
    new, written = frames.cut(old, final_frame)
    envs = jnp.arange(num_envs)
    opened = written > 0
    drop = buffer.tree.num_leaves
    leaf = lambda slot: jnp.where(opened, envs * slots + slot, drop)
    tree = prioritized.tree_set(buffer.tree, leaf((old.position - 1) % slots),
                                jnp.broadcast_to(buffer.max_priority, (num_envs,)))
    tree = prioritized.tree_set(tree, leaf(old.position), jnp.zeros((num_envs,), jnp.float32))
    return buffer.replace(frames=new, tree=tree), written
