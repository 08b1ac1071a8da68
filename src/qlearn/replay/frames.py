"""Replay for stacked image observations that stores every frame once (uint8).

A DQN Atari observation is a stack of the last 4 84x84 frames, and consecutive
observations share 3 of them, so storing ``obs`` and ``next_obs`` of 1M transitions
takes 56 GB, and storing each stack once 28 GB. Here each environment has its own ring
of frame slots; a slot holds the newest frame of one observation plus the transition
that starts from it (action, reward, discount, behaviour probability, ``last``), and
the stacks are rebuilt when sampled: ``obs`` from the slot and the 3 before it,
``next_obs`` from the next slot. 1M slots take 1M x (84 x 84 + 19) bytes = 7.08 GB.

Episode boundaries. A slot marked ``first`` holds the first frame of an episode; a stack
never reaches back past it: the missing older frames repeat the first frame, exactly as
Gymnasium's ``FrameStackObservation(padding_type="reset")`` builds the stack at an
episode start (so sampled stacks equal the ones the agent saw). When an episode ends
(termination or truncation), its final frame, the newest frame of the pre-reset
``next_obs``, is written to one extra slot that starts no transition; the reset
observation's frame follows with ``first`` set. A transition is sampled only if its
slot starts one, its next slot is written, and (once the ring has wrapped) its 3 older
slots have not been overwritten.

Sampling: an env uniformly, then a slot uniformly among its written ones; candidates that
start no transition (an extra slot, the newest slot, the oldest 3) are redrawn, up to
``NUM_DRAWS`` times per sample, which is uniform over the valid slots given one is drawn.
If a fraction q of the slots is invalid, all draws miss with probability q**NUM_DRAWS
(1e-13 even for q = 0.4, a 20-slot ring of 6-step episodes; about 1e-64 for Atari) and
the last draw is used as it is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

NUM_DRAWS = 32


@struct.dataclass
class FrameBuffer:
    frames: jax.Array  # uint8 [num_envs, slots, *frame_shape]
    action: jax.Array  # int32 [num_envs, slots]
    reward: jax.Array  # float32 [num_envs, slots]
    discount: jax.Array  # float32 [num_envs, slots]
    action_prob: jax.Array  # float32 [num_envs, slots]
    last: jax.Array  # bool [num_envs, slots]: the (learning) episode ends at this transition
    first: jax.Array  # bool [num_envs, slots]: the frame is the first of its episode
    starts: jax.Array  # bool [num_envs, slots]: a transition starts at this slot
    position: jax.Array  # int32 [num_envs]: the next slot to write
    size: jax.Array  # int32 [num_envs]: written slots (<= slots)

    @property
    def num_slots(self) -> int:
        return self.frames.shape[1]


def bytes_per_slot(frame_shape) -> int:
    """Bytes one slot takes: the frame plus action, reward, discount, probability (4 each)
    and three flags (1 each)."""
    size = 1
    for d in frame_shape:
        size *= d
    return size + 4 * 4 + 3


def init(frame_shape, capacity: int, num_envs: int) -> FrameBuffer:
    """Empty buffer of ``capacity`` slots in all, ``ceil(capacity / num_envs)`` per env."""
    slots = -(-capacity // num_envs)
    shape = (num_envs, slots)
    return FrameBuffer(
        frames=jnp.zeros(shape + tuple(frame_shape), jnp.uint8),
        action=jnp.zeros(shape, jnp.int32), reward=jnp.zeros(shape, jnp.float32),
        discount=jnp.zeros(shape, jnp.float32), action_prob=jnp.zeros(shape, jnp.float32),
        last=jnp.zeros(shape, bool), first=jnp.zeros(shape, bool),
        starts=jnp.zeros(shape, bool), position=jnp.zeros((num_envs,), jnp.int32),
        size=jnp.zeros((num_envs,), jnp.int32))


def add(buffer: FrameBuffer, frame, first, action, reward, discount, action_prob, last,
        episode_end, final_frame, valid) -> FrameBuffer:
    """Write one vector step: for each env e with ``valid[e]``, the slot of its
    observation's newest frame ``frame[e]`` and the transition from it; if its episode
    ended, also the extra slot of ``final_frame[e]`` (the pre-reset next observation's
    newest frame). All arguments have leading dim num_envs."""
    num_envs, slots = buffer.starts.shape
    envs = jnp.arange(num_envs)
    extra = jnp.logical_and(valid, episode_end)
    here = jnp.where(valid, buffer.position, slots)  # out of range -> dropped
    after = jnp.where(extra, (buffer.position + 1) % slots, slots)

    def put(array, index, value):
        return array.at[envs, index].set(value, mode="drop")

    frames = put(put(buffer.frames, here, frame), after, final_frame)
    starts = put(put(buffer.starts, here, True), after, False)
    first_flags = put(put(buffer.first, here, first), after, False)
    written = valid.astype(jnp.int32) + extra.astype(jnp.int32)
    return buffer.replace(
        frames=frames, starts=starts, first=first_flags,
        action=put(buffer.action, here, action), reward=put(buffer.reward, here, reward),
        discount=put(buffer.discount, here, discount),
        action_prob=put(buffer.action_prob, here, action_prob),
        last=put(buffer.last, here, last),
        position=((buffer.position + written) % slots).astype(jnp.int32),
        size=jnp.minimum(buffer.size + written, slots).astype(jnp.int32))


def stack(buffer: FrameBuffer, env, slot, stack_size: int):
    """The observation whose newest frame is at (env, slot): [stack_size, *frame_shape],
    oldest first, repeating an episode's first frame instead of reaching past it."""
    slots = buffer.num_slots
    indices = [slot]
    for lag in range(1, stack_size):
        previous = indices[-1]
        indices.append(jnp.where(buffer.first[env, previous], previous, (slot - lag) % slots))
    return buffer.frames[env, jnp.stack(indices[::-1])]


def _sampleable(buffer: FrameBuffer, env, offset, stack_size: int):
    """Whether the slot ``offset`` places after the oldest written one starts a
    transition with an intact history and a written next slot."""
    slots = buffer.num_slots
    size = buffer.size[env]
    slot = (buffer.position[env] - size + offset) % slots
    history = jnp.where(size >= slots, stack_size - 1, 0)
    ok = (offset >= history) & (offset <= size - 2) & buffer.starts[env, slot]
    return ok, slot


def sample(buffer: FrameBuffer, key, batch_size: int, stack_size: int, length: int = 1):
    """``batch_size`` windows of ``length`` consecutive transitions of one env, starting
    uniformly over the sampleable slots, with replacement.

    Returns (transitions, continues): a dict with obs, next_obs
    [batch, length, stack_size, *frame_shape] uint8 and action, reward, discount,
    action_prob, last [batch, length]; and continues [batch, length], True where step k+1
    is a sampleable transition of the same episode (False at the last step, after
    ``last`` and where the data ends), as ``qlearn.replay.uniform.Window`` has it.
    """
    num_envs, slots = buffer.starts.shape
    env_key, offset_key = jax.random.split(key)
    env = jax.random.randint(env_key, (batch_size, NUM_DRAWS), 0, num_envs)
    offset = jax.random.randint(offset_key, (batch_size, NUM_DRAWS), 0,
                                jnp.maximum(buffer.size[env], 1))
    env, slot, offset = pick_sampleable(buffer, env, offset, stack_size)
    return gather(buffer, env, slot, offset, stack_size, length)


def pick_sampleable(buffer: FrameBuffer, env, offset, stack_size: int):
    """Of candidates (env, offset) [batch, draws], the first sampleable one of each row
    (the last draw if none is). Returns (env, slot, offset) [batch]."""
    draws = env.shape[1]
    ok, slot = _sampleable(buffer, env, offset, stack_size)
    pick = jnp.where(ok.any(axis=1), jnp.argmax(ok, axis=1), draws - 1)
    choose = lambda x: jnp.take_along_axis(x, pick[:, None], axis=1)[:, 0]
    return choose(env), choose(slot), choose(offset)


def gather(buffer: FrameBuffer, env, slot, offset, stack_size: int, length: int):
    """The windows of ``length`` transitions starting at (env, slot) [batch] (``offset``:
    the slot's place after the oldest written one); returns ``sample``'s
    (transitions, continues)."""
    batch_size = env.shape[0]
    slots = buffer.num_slots
    steps = jnp.arange(length)
    env_k = jnp.broadcast_to(env[:, None], (batch_size, length))
    slot_k = (slot[:, None] + steps[None, :]) % slots
    build = jax.vmap(jax.vmap(lambda e, s: stack(buffer, e, s, stack_size)))
    following = (slot_k + 1) % slots
    transitions = {
        "obs": build(env_k, slot_k), "next_obs": build(env_k, following),
        "action": buffer.action[env_k, slot_k], "reward": buffer.reward[env_k, slot_k],
        "discount": buffer.discount[env_k, slot_k],
        "action_prob": buffer.action_prob[env_k, slot_k], "last": buffer.last[env_k, slot_k]}
    next_written = offset[:, None] + steps[None, :] + 1 <= buffer.size[env][:, None] - 2
    continues = next_written & buffer.starts[env_k, following] & ~transitions["last"]
    return transitions, continues.at[:, -1].set(False)


def cut(buffer: FrameBuffer, final_frame):
    """End every env's trajectory where it stands (a resumed run, whose envs restart):
    where an env's newest slot starts a transition whose next frame is not written yet,
    write ``final_frame[e]`` (the newest frame of its current observation, the true next
    observation) into an extra slot that starts nothing, and mark the transition ``last``
    (its discount is kept: the cut bootstraps, like a truncation). Envs whose episode has
    just ended are left as they are.

    Returns (buffer, slots written per env [num_envs] int32: 0 or 1).
    """
    num_envs, slots = buffer.starts.shape
    envs = jnp.arange(num_envs)
    newest = (buffer.position - 1) % slots
    open_ = (buffer.size > 0) & buffer.starts[envs, newest]
    here = jnp.where(open_, buffer.position, slots)  # out of range -> dropped
    put = lambda array, index, value: array.at[envs, index].set(value, mode="drop")
    written = open_.astype(jnp.int32)
    return buffer.replace(
        frames=put(buffer.frames, here, final_frame), starts=put(buffer.starts, here, False),
        first=put(buffer.first, here, False),
        last=put(buffer.last, jnp.where(open_, newest, slots), True),
        position=((buffer.position + written) % slots).astype(jnp.int32),
        size=jnp.minimum(buffer.size + written, slots).astype(jnp.int32)), written
