"""Distributed actors, Ape-X style (Horgan et al. 2018), for the host loop's environments.

Layout (one Ray process each)::

    actor i (N of them)          replay shard j (S of them)            driver = learner
    HostTrainer on its own   --> per-actor sub-buffers of        <-->  samples batches, runs
    vector env, local params     qlearn.replay.uniform; counts,        agent.update (jitted,
    copy, its own epsilon_i      dedup, back-pressure, params ref      several per call),
                             <--                                       publishes params,
                                                                       evaluates, run folder

* Actors reuse ``qlearn.loops.host.HostTrainer`` as it is: its ``init`` (envs, parameters)
  and its public ``collect_window`` (exploratory act, env step, the window-row format
  with the pre-reset next observation and termination-only discounts). Actor i explores with the
  constant epsilon_i = epsilon ** (1 + i * alpha / (N - 1)) (Ape-X; epsilon_0 = epsilon
  for N = 1), given as its own traced hyperparameter dict (epsilon_start = epsilon_end =
  epsilon_i). Every ``param_sync_period`` of its own env steps it pulls the newest
  published parameters. It ships windows of ``window_steps`` vector steps, each stamped
  (actor id, incarnation, sequence number).
* A replay shard keeps one ring buffer per actor (``host_replay.UniformReplay``, capacity
  ``buffer_size // num_actors``, a multiple of num_envs), so an env's consecutive steps are
  always ``num_envs`` slots apart and an n-step window (``agent.sample``) never mixes two
  actors; ``continues`` cuts windows at episode ends as in the single-process loop. When
  an actor restarts (a new incarnation registers) or a sequence number is skipped, the
  newest row of its buffer is marked ``last`` (a cut that bootstraps, like a truncation),
  so no window joins the two trajectories. A window is accepted once: a sequence number at
  or below the last accepted one of that incarnation, or a window of an older incarnation,
  is rejected and not counted.
* Counting: the run's step counter is the sum over shards of the env steps of accepted
  windows (window rows x num_envs). It never counts a transition twice.
* The learner (the driver process, where the accelerator is) does ``num_gradient_steps``
  updates per ``train_period`` accepted env steps once ``learning_starts`` are in, as the
  host loop does, ``updates_per_call`` at a time (one jitted ``lax.scan``), with the next
  sample request in flight while it updates. Sampling across actors and shards is uniform
  over stored transitions (each batch slot picks a sub-buffer in proportion to its size).
  With ``prioritized_replay`` it is proportional to priority over all of them (each slot
  picks a shard, then a sub-buffer, by priority total); the actors give new windows their
  initial priorities, the learner weights each update by importance and sends the new
  priorities back to the shards (``apex_workers``).
  The target network is updated when the learner's clock (learning_starts + updates x
  train_period / num_gradient_steps, in env steps) crosses a multiple of
  ``target_update_period`` (the host loop's cadence; the accepted count stands still
  while actors wait on back-pressure). Parameters are published (``ray.put``) every
  ``updates_per_publish`` updates.
* Back-pressure, two bounds: (1) an actor has at most ``max_inflight_windows`` adds
  unacknowledged (it waits on the oldest before sending more), so replay memory and Ray's
  object store hold at most N x k windows in transit; (2) actors pause while the accepted
  env steps exceed what the learner's updates cover (updates / num_gradient_steps x
  train_period, plus learning_starts) by more than ``max_lag_steps`` (0: no bound), so
  the replay ratio of the config holds even when the learner is the slower side.
* Restarts: actors are Ray actors with ``max_restarts = max_actor_restarts`` and their
  run task is retried on the restarted actor, which registers a new incarnation (fresh
  envs, own seed from (seed, actor id, incarnation)) and resumes sending. Replay shards
  and the driver are not restarted.

The actors and shards are in ``qlearn.distributed.apex_workers``. Counts are env steps
(``updates_per_call`` and ``updates_per_publish`` count learner updates). Ray comes
from ``qlearn.distributed.ray_runtime``, only when a run starts.
"""

from __future__ import annotations

import dataclasses
import math
import time
import uuid

import jax
import numpy as np

from qlearn.distributed import ray_runtime
from qlearn.distributed.apex_config import ApexConfig, sub_buffer_capacity
from qlearn.distributed.apex_checkpoint import ApexCheckpoints, ApexState
from qlearn.distributed.apex_sampling import (choose_sources, global_importance_weights,
                                              pick_sources, take_sources)
from qlearn.distributed.apex_workers import (Actor, ReplayShard, actor_epsilons,
                                             jax_cache_options, minimal_replay, ray_module)
from qlearn.loops import host, interfaces, skeleton

# Seconds without any accepted window after which the driver gives up.
STALL_TIMEOUT_S = 300.0
_POLL_S = 0.002


class ApexTrainer(ApexCheckpoints, interfaces.Trainer):
    """An Ape-X run: the driver holds the learner and is an ``interfaces.Trainer`` like the
    other loops (its iteration is one window of every actor's envs), so ``Trainer.run``
    and the run driver drive it unchanged. See the module docstring.

    Args:
      agent_config: the validated agent config (host loop).
      train_config: the validated ``TrainConfig`` (host loop).
      apex: ApexConfig (validated).
      env: None (``train_config.env``), a Gymnasium id or an env factory (picklable).
    """

    paced = False  # a chunk lasts as long as the actors take to fill it: the fixed plan

    def __init__(self, agent_config, train_config, apex: ApexConfig, env=None):
        self.apex = apex
        self.source = train_config.env if env is None else env
        # The driver's own HostTrainer evaluates, holds the held-out states and builds
        # the agent; its replay is never used, so it is made minimal.
        self.local = host.HostTrainer(minimal_replay(agent_config, train_config.num_envs),
                                      train_config, env, replay="uniform")
        self._set_up(agent_config, train_config, self.local.agent)
        self.observation_shape = self.local.observation_shape
        self.sizes = dataclasses.replace(self.sizes, collect_steps=apex.window_steps,
                                         iteration_steps=apex.window_steps
                                         * train_config.num_envs)
        self.epsilons = actor_epsilons(apex.num_actors, apex.apex_epsilon, apex.apex_alpha)
        self.capacity = sub_buffer_capacity(agent_config.buffer_size, apex.num_actors,
                                            train_config.num_envs)
        self.shard_of = [i % apex.num_replay_shards for i in range(apex.num_actors)]
        self.shard_actors = [[i for i in range(apex.num_actors) if self.shard_of[i] == j]
                             for j in range(apex.num_replay_shards)]
        self.extra_config = {"distributed": {"kind": "apex", **dataclasses.asdict(apex)}}
        self.prioritized = agent_config.prioritized_replay
        self._learn = jax.jit(self._learn_prioritized if self.prioritized else self._learn_impl)
        self._update_target = jax.jit(self.agent.update_target)
        self.actors, self.shards, self.run_refs = [], [], []
        self._ray_started = False
        self.final_report = None  # after stop(): the shards' and actors' reports
        self.learner_updates = 0  # gradient steps done, as of the last chunk
        self._frozen = None

    # ----- the skeleton's Trainer interface ---------------------------------------------
    def init_state(self, hyperparams) -> ApexState:
        """Start Ray (unless running), the replay shards and the actors."""
        local = self.local.init(hyperparams)
        state = ApexState(agent=local.agent, key=local.key, step=0, book=local.book,
                          last_progress=time.monotonic())
        self._start(state, hyperparams)
        return state

    def _start(self, state: ApexState, hyperparams, snapshots=None) -> None:
        """Start Ray (unless running), the replay shards (with ``snapshots``: a
        checkpoint's, see ``apex_checkpoint``), then the actors."""
        ray = ray_module()
        apex, c = self.apex, self.train_config
        if ray_runtime.connect("distributed", "apex", apex.ray_address,
                               num_cpus=apex.num_actors + apex.num_replay_shards,
                               log_to_driver=False):
            self._ray_started = True
        shard_cls = ray.remote(num_cpus=1, max_restarts=0)(ReplayShard)
        # Named, so that actors are given a name, not a handle: Ray cannot promise to
        # restart an actor whose constructor arguments live in its object store, which
        # an actor handle does (ray-project/ray#53727).
        run_id = uuid.uuid4().hex[:12]
        self.shard_names = [f"qlearn-apex-{run_id}-shard-{j}"
                            for j in range(apex.num_replay_shards)]
        self.shards = [shard_cls.options(name=name).remote(
            ids, self.agent, c.num_envs, self.capacity,
            np.zeros(self.observation_shape, self.local.observation_dtype),
            float(hyperparams["gamma"]), jax_cache_options())
            for name, ids in zip(self.shard_names, self.shard_actors)]
        if snapshots is not None:
            ray.get([shard.restore.remote(snapshot)
                     for shard, snapshot in zip(self.shards, snapshots)])
        self._publish(state, force=True)
        actor_cls = ray.remote(num_cpus=1, max_restarts=apex.max_actor_restarts,
                               max_task_retries=-1)(Actor)
        self.actors = [actor_cls.remote(i, self.agent_config, c, self.source, self.epsilons[i],
                                        apex, self.shard_names[self.shard_of[i]],
                                        jax_cache_options())
                       for i in range(apex.num_actors)]
        # Lock-step actors wait for the driver's turns (``_lock_step_round``).
        self.run_refs = [] if apex.lock_step else [actor.run.remote() for actor in self.actors]

    def run_chunk(self, state: ApexState, hyperparams, plan):
        """Learn until the counter reaches the plan's end and every update due is done,
        then evaluate if due.

        The counter moves in whole windows and actors keep stepping while the driver
        evaluates, so a chunk may end past its planned step (by at most about
        ``max_lag_steps`` plus the windows in flight); ``metrics["step"]`` is the true
        count.
        """
        start, num_iterations, evaluate = plan
        chunk_start = skeleton.update_totals(state.book)  # for the chunk's training metrics
        if state.restored:  # a checkpoint's state: its shards, then new actors
            self._start(state, hyperparams, state.snapshots)
            state.restored, state.snapshots = False, None
            # the stall clock starts now (a restored state's is 0: every resumed free
            # run stopped at once with "no window accepted")
            state.last_progress = time.monotonic()
        planned_end = start + num_iterations * self.sizes.iteration_steps
        end = max(planned_end, state.step)
        target = None  # updates to finish the chunk with, fixed once the end is reached
        while self.apex.lock_step and state.step < planned_end:
            self._lock_step_round(state, hyperparams)
        while not self.apex.lock_step:
            self._check_actors()
            if target is None and (state.step >= end or self._frozen is not None):
                if state.step >= self.train_config.total_steps:
                    # The final count (no window is lost); later chunks of the plan, if
                    # the actors got this far early, only evaluate.
                    state.step = self._freeze()
                # The updates due at this count are done before the chunk ends (the
                # host loop's ratio), whatever the actors add meanwhile.
                target = self._due(state.step)
            due = self._due(state.step) if target is None else target
            if due - state.updates >= self.apex.updates_per_call:
                self._learn_step(state, hyperparams)
            elif target is not None:
                break
            else:
                before = state.step
                self._absorb(state, ray_module().get([s.stats.remote(a) for s, a in
                                                zip(self.shards, self._allowed(state))]))
                if state.step == before:
                    if time.monotonic() - state.last_progress > STALL_TIMEOUT_S:
                        raise RuntimeError(f"apex: no window accepted for {STALL_TIMEOUT_S} s "
                                           f"(step {state.step})")
                    time.sleep(_POLL_S)
        if planned_end >= self.final_step:  # the run's last chunk
            self.stop()
        self.learner_updates = state.updates
        return state, self.local.close_chunk(state, hyperparams, evaluate, self.epsilons[0],
                                             chunk_start)

    def view(self, state: ApexState) -> interfaces.View:
        return self.local.view(state)

    def params_template(self):
        return self.local.params_template()

    def evaluate_params(self, params, seed: int):
        return self.local.evaluate_params(params, seed)

    def _lock_step_round(self, state: ApexState, hyperparams) -> None:
        """One turn of every actor in id order (a window each, stored before the next
        actor starts), then the learner's updates due at the new count."""
        ray = ray_module()
        for actor in self.actors:
            ray.get(actor.send_window.remote())
        self._absorb(state, ray.get([shard.stats.remote() for shard in self.shards]))
        while self._due(state.step) - state.updates >= self.apex.updates_per_call:
            self._learn_step(state, hyperparams)

    # ----- the learner -------------------------------------------------------------------
    def _due(self, step: int) -> int:
        """Gradient steps due after ``step`` accepted env steps (the host loop's ratio:
        num_gradient_steps per train_period from learning_starts on)."""
        c = self.agent_config
        if step < c.learning_starts:
            return 0
        return c.num_gradient_steps * ((step - c.learning_starts) // c.train_period + 1)

    def _allowed(self, state: ApexState) -> list[float]:
        """Each shard's bound on its accepted env steps (its share of the actors)."""
        lag = self.apex.max_lag_steps
        if lag == 0:
            return [math.inf] * len(self.shards)
        covered = self._covered(state.updates)
        return [(covered + lag) * len(ids) / self.apex.num_actors for ids in self.shard_actors]

    def _request(self, state: ApexState):
        """One sample request per shard, each with its own split of the learner's key."""
        state.key, *keys = jax.random.split(state.key, len(self.shards) + 1)
        return [shard.sample.remote(self.apex.updates_per_call, key, allowed)
                for shard, key, allowed in zip(self.shards, keys, self._allowed(state))]

    def _absorb(self, state: ApexState, stats: list[dict]) -> None:
        step = sum(s["accepted_steps"] for s in stats)
        if step > state.step:
            state.last_progress = time.monotonic()
        state.step = max(state.step, step)
        state.book = skeleton.count_episodes(state.book,
                                             sum(s["finished_return_sum"] for s in stats),
                                             sum(s["finished_count"] for s in stats))

    def _learn_step(self, state: ApexState, hyperparams) -> None:
        ray = ray_module()
        refs = state.pending if state.pending is not None else self._request(state)
        state.pending = None
        replies = ray.get(refs)
        self._absorb(state, [stats for _, stats in replies])
        if any(batches is None for batches, _ in replies):  # a shard is still empty
            time.sleep(_POLL_S)
            return
        m = self.apex.updates_per_call
        # Next batches in flight while this update runs.
        if self._due(state.step) - state.updates >= 2 * m and not self.apex.lock_step:
            state.pending = self._request(state)
        sizes = np.asarray([stats["size"] for _, stats in replies], np.float32)
        stacked = jax.tree_util.tree_map(lambda *x: np.stack(x), *[b for b, _ in replies])
        state.key, choose_key = jax.random.split(state.key)
        if self.prioritized:
            totals = np.asarray([stats["priority_total"] for _, stats in replies], np.float32)
            state.agent, sums, shard, new = self._learn(
                state.agent, hyperparams, stacked, totals, sizes, choose_key, state.step)
            self._send_priorities(np.asarray(shard), jax.device_get(new))
        else:
            state.agent, sums = self._learn(state.agent, hyperparams, stacked, sizes,
                                                choose_key)
        covered_before = self._covered(state.updates)
        state.updates += m
        state.book = skeleton.count_losses(state.book, sums, m)
        # The target update fires by the learner's clock (the env steps its updates stand
        # for), not the accepted count: while actors wait on back-pressure the count stands
        # still but the learner goes on, as the host loop's updates and steps go together.
        period = self.agent_config.target_update_period
        if self._covered(state.updates) // period > covered_before // period:
            state.agent = self._update_target(state.agent, hyperparams)
        self._publish(state)

    def _covered(self, updates: int) -> int:
        """The env steps ``updates`` gradient steps stand for at the config's ratio:
        learning_starts + updates x train_period / num_gradient_steps."""
        c = self.agent_config
        return c.learning_starts + updates * c.train_period // c.num_gradient_steps

    def _learn_impl(self, agent_state, hyperparams, stacked, sizes, key):
        """``updates_per_call`` gradient steps (a scan) on batches [S, M, B, ...]."""
        return skeleton.gradient_steps(self.agent, agent_state, hyperparams,
                                       choose_sources(stacked, sizes, key), lambda b: b)

    def _learn_prioritized(self, agent_state, hyperparams, stacked, totals, sizes, key,
                           step):
        """``updates_per_call`` gradient steps on prioritised batches [S, M, B, ...]: each
        slot takes shard s with probability totals[s] / sum, so a window's probability
        over all shards is its priority / the sum of all; its importance weight is
        (N P)^-beta over the batch maximum (N: the stored transitions, beta at ``step``).
        The M batches are drawn before the first update, so the updates of a call see
        the priorities of its start. Returns (agent state, stat sums, each slot's shard
        [M, B], and the slots' sources, indices, draw counts and new priorities)."""
        shard = pick_sources(totals, key, stacked["priority"].shape[1:3])
        picked = take_sources(stacked, shard)
        weights = global_importance_weights(picked["priority"], totals, sizes,
                                            self.agent.importance_exponent(hyperparams, step))
        batches = picked["window"].replace(weights=weights)

        def one(carry, batch):
            agent_state, sums = carry
            agent_state, stats, priorities = self.agent.update_with_priorities(
                agent_state, hyperparams, batch)
            return (agent_state, skeleton.add_stats(sums, stats)), priorities

        (agent_state, sums), priorities = jax.lax.scan(
            one, (agent_state, skeleton.zero_stats()), batches)
        new = {"source": picked["source"], "indices": batches.indices,
               "drawn_at": picked["drawn_at"], "priorities": priorities}
        return agent_state, sums, shard, new

    def _send_priorities(self, shard, new: dict) -> None:
        """Each shard's slots' new priorities (the others' marked -1). Not awaited: a
        shard runs its calls in the order the driver sent them, so every sample request
        sent after this sees them (the one already in flight does not)."""
        flat = {name: np.asarray(value).reshape(-1) for name, value in new.items()}
        shard = shard.reshape(-1)
        for j, handle in enumerate(self.shards):
            handle.update_priorities.remote(np.where(shard == j, flat["source"], -1),
                                            flat["indices"], flat["drawn_at"],
                                            flat["priorities"])

    def _publish(self, state: ApexState, force: bool = False) -> None:
        version = state.updates // self.apex.updates_per_publish
        if not force and version <= state.published:
            return
        ray = ray_module()
        ref = ray.put(jax.device_get(state.agent.params))
        ray.get([shard.set_params.remote(version, [ref]) for shard in self.shards])
        state.published = version

    def _check_actors(self) -> None:
        """Raise if an actor's run ended with an error (its restarts used up)."""
        ray = ray_module()
        done, _ = ray.wait(self.run_refs, num_returns=len(self.run_refs), timeout=0)
        for ref in done:
            ray.get(ref)  # raises the actor's error

    # ----- shutting down -----------------------------------------------------------------
    def stop(self) -> int | None:
        """Freeze the shards' counts, stop the actors, keep the shards' report
        (``final_report``) and end the Ray processes. Returns the final count of accepted
        env steps (None if already stopped)."""
        if not self.shards:
            return None
        ray = ray_module()
        total = self._freeze()
        # the checkpoint written after the last chunk needs them
        self.final_snapshots = ray.get([shard.snapshot.remote() for shard in self.shards])
        ready, _ = ray.wait(self.run_refs, num_returns=len(self.run_refs), timeout=30) \
            if self.run_refs else ([actor.summary.remote() for actor in self.actors], [])
        summaries = []
        for ref in ready:
            try:
                summaries.append(ray.get(ref))
            except Exception as error:  # reported, not raised: the run itself is over
                summaries.append({"error": repr(error)})
        reports = ray.get([shard.report.remote() for shard in self.shards])
        self.final_report = {"shards": reports, "actors": summaries, "accepted_steps": total}
        for handle in self.actors + self.shards:
            ray.kill(handle, no_restart=True)
        self.actors, self.shards, self.run_refs = [], [], []
        return total

    def _freeze(self) -> int:
        """Make the shards accept nothing more; returns the final accepted env steps."""
        if self._frozen is None:
            ray = ray_module()
            self._frozen = sum(ray.get([shard.stop.remote() for shard in self.shards]))
        return self._frozen

    def close(self) -> None:
        try:
            self.stop()
        finally:
            self.local.close()
            if self._ray_started:
                ray_runtime.shutdown()
                self._ray_started = False


def make_trainer(agent_config, train_config, apex: ApexConfig, env=None) -> ApexTrainer:
    """Validate and build an Ape-X run (Ray is needed from here on)."""
    apex.validate(agent_config, train_config)
    host.validate(agent_config, train_config, env)
    ray_module()
    ray_runtime.check_address(ray_runtime.address_or_env(apex.ray_address))
    return ApexTrainer(agent_config, train_config, apex, env)


def trainer_from_config(agent_config, train_config, distributed: dict) -> ApexTrainer:
    """The Ape-X run of a run folder's config.json (its "distributed" entry)."""
    options = {k: v for k, v in distributed.items() if k != "kind"}
    return make_trainer(agent_config, train_config, ApexConfig(**options))
