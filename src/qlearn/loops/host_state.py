"""The host loop's state between iterations, and its checkpoint form.

A checkpoint holds everything a run carries except the Gymnasium envs, whose states
cannot be saved: learner (parameters, target, optimiser), replay, key, step count, the
envs' last observations and running returns, the per-ring replay write counts and the
bookkeeping. ``to_tree`` / ``from_tree`` turn a ``HostState`` into a tree of arrays and
back; ``template`` gives the tree's shapes and dtypes without computing anything.

The replay goes into the tree itself (``replay_files=None``: a sweep trial's checkpoint
bytes) or beside it (``qlearn.loops.replay_files``: only the slots written since the last
checkpoint are written; the tree then holds the buffer's small leaves and a reference).

Counts are env steps.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from qlearn.core import seeding
from qlearn.loops import host_replay, skeleton
from qlearn.loops.replay_files import ReplayFiles

# The bookkeeping's host numbers, with the dtypes they are saved in.
_BOOK_NUMBERS = {"best_eval_return": np.float32, "finished_return_sum": np.float64,
                 "finished_count": np.int64, "loss_sum": np.float32, "loss_count": np.int64,
                 "abs_td_sum": np.float32, "evaluations": np.int64}


@dataclasses.dataclass
class HostState:
    """A host run between iterations: device arrays (learner, replay, key), the envs'
    host arrays and the skeleton's bookkeeping (host numbers for the counts).

    ``replay_writes`` [rings] counts the slots written into each replay ring (one ring
    for uniform replay, one per env for frame replay), so a checkpoint can write only the
    new ones. ``restored``: read from a checkpoint; the envs must be reset and the
    episodes in flight cut before the next step (``HostTrainer.resume_envs``).
    """

    agent: Any
    buffer: Any
    key: jax.Array
    step: int
    obs: np.ndarray  # [num_envs, *obs_shape]
    first: np.ndarray  # [num_envs] bool: obs is the first of its episode
    pending_reset: np.ndarray  # [num_envs] bool: NEXT_STEP mode, the next step resets
    lives: np.ndarray | None
    episode_return: np.ndarray  # [num_envs] raw score of the running episodes
    book: skeleton.Bookkeeping
    replay_writes: np.ndarray | None = None  # int64 [rings]
    restored: bool = False


def _number(value, dtype):
    """A host number (or a ShapeDtypeStruct of a template) as a 0-d array of ``dtype``."""
    if isinstance(value, jax.ShapeDtypeStruct):
        return value
    return np.asarray(jax.device_get(value), dtype)


def to_tree(state: HostState, buffer_tree=None) -> dict:
    """The checkpoint tree of ``state`` (arrays only; no env objects).

    ``buffer_tree``: what stands for the replay (default: the buffer itself)."""
    book = book_tree(state.book)
    if state.lives is None:
        lives = np.zeros(np.shape(state.first), np.int64)
    else:
        lives = _number(state.lives, np.int64)
    return {
        "agent": serialization.to_state_dict(state.agent),
        "buffer": serialization.to_state_dict(state.buffer) if buffer_tree is None
        else buffer_tree,
        "key": state.key, "step": _number(state.step, np.int64), "obs": state.obs,
        "first": state.first, "pending_reset": state.pending_reset, "lives": lives,
        "has_lives": np.asarray(state.lives is not None),
        "episode_return": state.episode_return, "book": book,
        "replay_writes": state.replay_writes}


def book_tree(book: skeleton.Bookkeeping) -> dict:
    """The bookkeeping (host numbers for the counts) as a tree of arrays."""
    tree = {name: _number(getattr(book, name), dtype) for name, dtype in _BOOK_NUMBERS.items()}
    tree.update(heldout_obs=book.heldout_obs,
                best_params=serialization.to_state_dict(book.best_params))
    return tree


def book_from_tree(template: skeleton.Bookkeeping, tree: dict) -> skeleton.Bookkeeping:
    """``book_tree`` back: arrays on the device, Python numbers for the counts."""
    best = serialization.from_state_dict(template.best_params, tree["best_params"])
    return skeleton.Bookkeeping(
        heldout_obs=jnp.asarray(tree["heldout_obs"]),
        best_params=jax.tree_util.tree_map(jnp.asarray, best),
        best_eval_return=jnp.float32(tree["best_eval_return"]),
        finished_return_sum=float(tree["finished_return_sum"]),
        finished_count=int(tree["finished_count"]),
        loss_sum=np.float32(tree["loss_sum"]), loss_count=int(tree["loss_count"]),
        abs_td_sum=np.float32(tree["abs_td_sum"]), evaluations=int(tree["evaluations"]))


def from_tree(template: HostState, tree: dict, buffer=None) -> HostState:
    """The HostState of a checkpoint tree (``restored`` set), on the device where it
    computes; ``buffer``: the replay when it was kept beside the tree."""
    device = lambda t: jax.tree_util.tree_map(jnp.asarray, t)
    agent = device(serialization.from_state_dict(template.agent, tree["agent"]))
    if buffer is None:
        buffer = device(serialization.from_state_dict(template.buffer, tree["buffer"]))
    book = book_from_tree(template.book, tree["book"])
    return HostState(
        agent=agent, buffer=buffer, key=jnp.asarray(tree["key"]), step=int(tree["step"]),
        obs=np.asarray(tree["obs"]), first=np.asarray(tree["first"], bool),
        pending_reset=np.asarray(tree["pending_reset"], bool),
        lives=np.asarray(tree["lives"]) if bool(tree["has_lives"]) else None,
        episode_return=np.asarray(tree["episode_return"], np.float64), book=book,
        replay_writes=np.asarray(tree["replay_writes"], np.int64), restored=True)


def template(agent_state, buffer, heldout_obs, num_envs: int, observation_shape,
             observation_dtype, num_rings: int) -> HostState:
    """A HostState of ShapeDtypeStructs: ``agent_state``, ``buffer``, ``heldout_obs``
    are shape trees (``jax.eval_shape``)."""
    spec = jax.ShapeDtypeStruct
    scalar = lambda dtype: spec((), dtype)
    book = skeleton.Bookkeeping(heldout_obs=heldout_obs, best_params=agent_state.params,
                                **{name: scalar(dtype) for name, dtype in
                                   _BOOK_NUMBERS.items()})
    return HostState(
        agent=agent_state, buffer=buffer, key=spec((2,), jnp.uint32), step=scalar(np.int64),
        obs=spec((num_envs,) + tuple(observation_shape), np.dtype(observation_dtype)),
        first=spec((num_envs,), np.bool_), pending_reset=spec((num_envs,), np.bool_),
        lives=spec((num_envs,), np.int64), episode_return=spec((num_envs,), np.float64),
        book=book, replay_writes=spec((num_rings,), np.int64))


class HostCheckpoints:
    """The checkpoint half of ``qlearn.loops.host.HostTrainer`` (a mixin): the
    ``interfaces.Trainer`` methods that save and restore a run, and what a resume does
    to the envs and the replay."""

    resumable = True
    replay_files = None  # ReplayFiles of a run folder, made at the first use

    def _buffer_template(self):
        example = jnp.zeros(self.observation_shape, self.observation_dtype)
        return jax.eval_shape(lambda: self.replay.init(
            example, self.agent_config.buffer_size, self.train_config.num_envs))

    def _state_template(self) -> HostState:
        c = self.train_config
        example = jnp.zeros(self.observation_shape, self.observation_dtype)
        agent = jax.eval_shape(lambda k: self.agent.init(k, example, self.hyperparams),
                               seeding.seed_keys(0, 1)[0])
        heldout = jax.ShapeDtypeStruct((c.num_heldout_states,) + tuple(self.observation_shape),
                                       example.dtype)
        return template(agent, self._buffer_template(), heldout, c.num_envs,
                        self.observation_shape, self.observation_dtype,
                        self.replay.num_rings(c.num_envs))

    def _files(self, buffer) -> ReplayFiles:
        if self.replay_files is None:
            self.replay_files = ReplayFiles(self.replay.ring_shape(buffer),
                                            host_replay.ring_part(buffer)[1])
        return self.replay_files

    def state_template(self, folder=None):
        """Shapes and dtypes of a checkpoint's tree (nothing computed); with ``folder``
        the replay is kept beside it (``qlearn.loops.replay_files``)."""
        state = self._state_template()
        if folder is None:
            return to_tree(state)
        return to_tree(state, self._files(state.buffer).template(state.buffer))

    def checkpoint_tree(self, state: HostState, folder=None):
        """The checkpoint's tree of ``state``; with ``folder`` (the run's checkpoints
        folder) the replay's new slots are written beside it and the tree refers to them."""
        if state.restored:  # not run since restored: the replay is not cut yet
            raise ValueError("a restored host state is checkpointed after it runs")
        if folder is None:
            return to_tree(state)
        ref = self._files(state.buffer).save(folder, state.step, state.buffer,
                                             state.replay_writes,
                                             self.train_config.keep_checkpoints)
        return to_tree(state, ref)

    def restore_state(self, tree, folder=None) -> HostState:
        """The HostState of a loaded checkpoint tree; the envs are reset and the episodes
        in flight cut when it next runs (``resume_envs``)."""
        state = self._state_template()
        buffer = None
        if folder is not None:
            buffer = self._files(state.buffer).restore(
                folder, int(tree["step"]), tree["buffer"], state.buffer,
                tree["replay_writes"])
            buffer = jax.tree_util.tree_map(jnp.asarray, buffer)
        return from_tree(state, tree, buffer)

    def resume_envs(self, state: HostState) -> None:
        """Continue a restored state: Gymnasium env states are not saved, so the envs are
        reset (seeded by the run's seed and the step) and the episodes in flight are cut:
        each env's newest transition is marked ``last`` (it keeps its discount, so it
        bootstraps like a truncation; frame replay also stores its next frame), and no
        transition or n-step window joins the cut episode to the new one. The cut
        episodes are not counted as finished."""
        self._open_envs()
        num_envs = self.train_config.num_envs
        state.buffer, cut = self.replay.cut(state.buffer, jnp.asarray(state.obs))
        state.replay_writes = state.replay_writes + np.asarray(cut, np.int64)
        if self.replay_files is not None:
            self.replay_files.mark_dirty(self.replay.dirty_slots(num_envs))
        seed = int(np.random.SeedSequence([self._seeds()[0], state.step]).generate_state(1)[0])
        obs, info = self.envs.reset(seed=seed)
        state.obs, state.first = obs, np.ones(num_envs, bool)
        state.pending_reset = np.zeros(num_envs, bool)
        state.lives = np.asarray(info["lives"]) if "lives" in info else None
        state.episode_return = np.zeros(num_envs, np.float64)
        state.restored = False
