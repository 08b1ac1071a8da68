"""Checkpoints of an Ape-X run (``qlearn.distributed.apex``): the learner's state (agent,
key, counts, bookkeeping) and every replay shard's (each actor's buffer, incarnation and
sequence number, the counts), in one tree of the checkpoint file.

Resuming starts the shards from their snapshots and then new actors: each registers as a
new incarnation, so, as after an actor's restart, the newest row of its buffer is cut
(marked ``last``; it bootstraps like a truncation) and its envs start afresh; Gymnasium
env states are not saved. In lock-step mode (``ApexConfig.lock_step``) the snapshot is
taken between turns, so learner and replay are of one instant; running free, actors keep
adding while the shards are read, and the checkpoint's step is the shards' count (the
learner may lag it by the updates of a few windows). The whole replay is in the file
(the host loop writes its own incrementally, ``qlearn.loops.replay_files``). Counts are
env steps.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from qlearn.distributed.apex_workers import SHARD_COUNTS, ray_module
from qlearn.loops import host_state, skeleton
from qlearn.loops.host_replay import UniformReplay

_LEARNER_COUNTS = ("step", "updates", "published")


@dataclasses.dataclass
class ApexState:
    """The driver's side of a run: the learner's arrays and the counters."""

    agent: Any
    key: jax.Array
    step: int  # env steps of accepted windows
    book: skeleton.Bookkeeping  # held-out states, best parameters, accumulators
    updates: int = 0
    published: int = 0
    pending: Any = None  # sample requests in flight
    last_progress: float = 0.0
    restored: bool = False  # read from a checkpoint: shards and actors start at next chunk
    snapshots: Any = None  # the checkpoint's replay shards, until then


class ApexCheckpoints:
    """The checkpoint half of ``ApexTrainer`` (a mixin): ``state_template``,
    ``checkpoint_tree`` and ``restore_state`` of ``qlearn.loops.interfaces.Trainer``."""

    resumable = True
    final_snapshots = None  # the shards' snapshots taken as the run stopped

    def _agent_template(self):
        example = jnp.zeros(self.observation_shape, self.local.observation_dtype)
        return jax.eval_shape(lambda k: self.agent.init(k, example, self.hyperparams),
                              jax.random.PRNGKey(0))

    def _shard_template(self, ids) -> dict:
        num_envs = self.train_config.num_envs
        example = jnp.zeros(self.observation_shape, self.local.observation_dtype)
        buffer = jax.eval_shape(lambda: UniformReplay(self.agent, num_envs).init(
            example, self.capacity, num_envs))
        count = jax.ShapeDtypeStruct((), np.int64)
        return {"buffers": {str(a): serialization.to_state_dict(buffer) for a in ids},
                "incarnation": {str(a): count for a in ids},
                "next_sequence": {str(a): count for a in ids},
                **{name: count for name in SHARD_COUNTS},
                "finished_return_sum": jax.ShapeDtypeStruct((), np.float64)}

    def _book_template(self, agent) -> skeleton.Bookkeeping:
        heldout = jax.ShapeDtypeStruct(
            (self.train_config.num_heldout_states,) + tuple(self.observation_shape),
            jnp.zeros((), self.local.observation_dtype).dtype)
        count = jax.ShapeDtypeStruct((), np.int64)
        return skeleton.Bookkeeping(heldout_obs=heldout, best_params=agent.params,
                                    best_eval_return=count, finished_return_sum=count,
                                    finished_count=count, loss_sum=count, loss_count=count,
                                    abs_td_sum=count, evaluations=count)

    def state_template(self, folder=None) -> dict:
        """Shapes and dtypes of the checkpoint's tree (nothing computed)."""
        agent = self._agent_template()
        book = {name: jax.ShapeDtypeStruct((), dtype)
                for name, dtype in host_state._BOOK_NUMBERS.items()}
        book.update(heldout_obs=self._book_template(agent).heldout_obs,
                    best_params=serialization.to_state_dict(agent.params))
        learner = {"agent": serialization.to_state_dict(agent),
                   "key": jax.ShapeDtypeStruct((2,), jnp.uint32), "book": book,
                   **{name: jax.ShapeDtypeStruct((), np.int64) for name in _LEARNER_COUNTS}}
        return {"learner": learner,
                "shards": {str(j): self._shard_template(ids)
                           for j, ids in enumerate(self.shard_actors)}}

    def checkpoint_tree(self, state, folder=None) -> dict:
        """The learner's state and every shard's snapshot (the whole replay)."""
        snapshots = self.final_snapshots
        if snapshots is None:
            snapshots = ray_module().get([shard.snapshot.remote() for shard in self.shards])
        step = max(state.step, sum(int(s["accepted_steps"]) for s in snapshots))
        learner = {"agent": serialization.to_state_dict(state.agent), "key": state.key,
                   "book": host_state.book_tree(state.book),
                   "step": np.asarray(step, np.int64),
                   "updates": np.asarray(state.updates, np.int64),
                   "published": np.asarray(state.published, np.int64)}
        return {"learner": learner, "shards": {str(j): s for j, s in enumerate(snapshots)}}

    def restore_state(self, tree: dict, folder=None):
        """The ApexState of a loaded checkpoint tree; its shards and new actors start
        with the next chunk."""
        agent = self._agent_template()
        learner = tree["learner"]
        restored_agent = serialization.from_state_dict(agent, learner["agent"])
        return ApexState(
            agent=jax.tree_util.tree_map(jnp.asarray, restored_agent),
            key=jnp.asarray(learner["key"]), step=int(learner["step"]),
            book=host_state.book_from_tree(self._book_template(agent), learner["book"]),
            updates=int(learner["updates"]), published=int(learner["published"]),
            restored=True,
            snapshots=[tree["shards"][str(j)] for j in range(len(self.shard_actors))])
