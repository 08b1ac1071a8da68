"""Distributed actors, Ape-X style (Horgan et al. 2018), for the host loop's environments.

Layout (one Ray process each)::

    actor i (N of them)          replay shard j (S of them)            driver = learner
    HostTrainer on its own   --> per-actor sub-buffers of        <-->  samples batches, runs
    vector env, local params     qlearn.replay.uniform; counts,        agent.update (jitted,
    copy, its own epsilon_i      dedup, back-pressure, params ref      several per call),
                             <--                                       publishes params,
                                                                       evaluates, run folder

* Actors reuse ``qlearn.loops.host.HostTrainer`` as it is: its ``init`` (envs, parameters)
  and ``_vector_step`` (exploratory act, env step, the window-row format with the
  pre-reset next observation and termination-only discounts). Actor i explores with the
  constant epsilon_i = epsilon ** (1 + i * alpha / (N - 1)) (Ape-X; epsilon_0 = epsilon
  for N = 1), given as its own traced hyperparameter dict (epsilon_start = epsilon_end =
  epsilon_i). Every ``param_sync_period`` of its own env steps it pulls the newest
  published parameters. It ships windows of ``window_steps`` vector steps, each stamped
  (actor id, incarnation, sequence number).
* A replay shard keeps one ring buffer per actor (``host.UniformReplay``, capacity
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
  The target network is updated when the learner's clock (learning_starts + updates x
  train_period / num_gradient_steps, in env steps) crosses a multiple of
  ``target_update_period`` (the host loop's cadence; the accepted count stands still
  while actors wait on back-pressure). Parameters are published (``ray.put``) every
  ``publish_period`` updates.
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

Counts are env steps. Ray comes from ``qlearn.distributed.ray_runtime``, only when a run
starts.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
import uuid
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qlearn.agents.registry import hyperparams as agent_hyperparams
from qlearn.distributed import ray_runtime
from qlearn.errors import ConfigError
from qlearn.loops import common, host
from qlearn.replay import uniform

# Seconds without any accepted window after which the driver gives up.
STALL_TIMEOUT_S = 300.0
_POLL_S = 0.002


@dataclass(frozen=True)
class ApexConfig:
    """How an Ape-X run is distributed. Counts are env steps.

    Attributes:
      num_actors: actor processes (N >= 1), each stepping ``num_envs`` envs.
      param_sync_period: an actor's own env steps between parameter pulls (>= 1).
      apex_epsilon: base epsilon of the Ape-X schedule, in [0, 1].
      apex_alpha: exponent spread alpha >= 0: epsilon_i = eps ** (1 + i * alpha / (N - 1)).
      window_steps: vector steps per window an actor ships to replay (>= 1).
      max_inflight_windows: adds an actor may have unacknowledged (>= 1).
      max_lag_steps: env steps actors may run ahead of the learner's replay ratio
        (>= 0; 0: unbounded).
      updates_per_call: gradient steps per learner call (one compiled scan, >= 1).
      publish_period: learner updates between parameter publications (>= 1).
      num_replay_shards: replay actors (1 <= S <= num_actors); actor i uses shard i % S.
      max_actor_restarts: times Ray restarts a dead actor (>= 0).
      ray_address: Ray cluster to join; "": $RAY_ADDRESS if set, else a local instance.
    """

    num_actors: int = 2
    param_sync_period: int = 400
    apex_epsilon: float = 0.4
    apex_alpha: float = 7.0
    window_steps: int = 8
    max_inflight_windows: int = 2
    max_lag_steps: int = 2_048
    updates_per_call: int = 4
    publish_period: int = 8
    num_replay_shards: int = 1
    max_actor_restarts: int = 3
    ray_address: str = ""


def _require(ok: bool, field: str, value, allowed: str) -> None:
    if not ok:
        raise ConfigError(field, value, allowed)


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def validate(apex: ApexConfig, agent_config, train_config) -> None:
    """Check the distribution options against the agent's and run's; one-line ConfigError."""
    for name, lowest in (("num_actors", 1), ("param_sync_period", 1), ("window_steps", 1),
                         ("max_inflight_windows", 1), ("max_lag_steps", 0),
                         ("updates_per_call", 1), ("publish_period", 1),
                         ("num_replay_shards", 1), ("max_actor_restarts", 0)):
        value = getattr(apex, name)
        _require(_is_int(value) and value >= lowest, name, value,
                 f"must be an integer >= {lowest}")
    _require(apex.num_replay_shards <= apex.num_actors, "num_replay_shards",
             apex.num_replay_shards, f"must be <= num_actors ({apex.num_actors})")
    _require(isinstance(apex.apex_epsilon, (int, float)) and 0 <= apex.apex_epsilon <= 1,
             "apex_epsilon", apex.apex_epsilon, "must be in [0, 1]")
    _require(isinstance(apex.apex_alpha, (int, float)) and apex.apex_alpha >= 0
             and math.isfinite(apex.apex_alpha), "apex_alpha", apex.apex_alpha,
             "must be a finite number >= 0")
    _require(isinstance(apex.ray_address, str), "ray_address", apex.ray_address,
             "must be a string")
    _require(apex.max_lag_steps == 0 or apex.max_lag_steps >= agent_config.train_period,
             "max_lag_steps", apex.max_lag_steps,
             f"must be 0 (unbounded) or >= train_period ({agent_config.train_period}), "
             f"else actors and learner wait on each other")
    num_envs = train_config.num_envs
    capacity = sub_buffer_capacity(agent_config.buffer_size, apex.num_actors, num_envs)
    need = max(getattr(agent_config, "n_step", 1) * num_envs, num_envs * apex.window_steps)
    _require(capacity >= need, "buffer_size", agent_config.buffer_size,
             f"gives each of the {apex.num_actors} actors {capacity} slots; needs at least "
             f"{need} (num_envs x max(n_step, window_steps)) per actor")
    _require(train_config.num_seeds == 1, "num_seeds", train_config.num_seeds,
             "must be 1 with distributed actors")


def sub_buffer_capacity(buffer_size: int, num_actors: int, num_envs: int) -> int:
    """Slots of each actor's replay: buffer_size // num_actors, down to a multiple of
    num_envs (so an env's steps stay num_envs slots apart across the wrap-around)."""
    return (buffer_size // num_actors) // num_envs * num_envs


def actor_epsilons(num_actors: int, epsilon: float, alpha: float) -> list[float]:
    """Ape-X's exploration rates epsilon_i = epsilon ** (1 + i * alpha / (N - 1)), i < N
    (Horgan et al. 2018, eq. 1; epsilon = 0.4, alpha = 7 in the paper); [epsilon] for N = 1."""
    if num_actors == 1:
        return [float(epsilon)]
    return [float(epsilon) ** (1 + i * alpha / (num_actors - 1)) for i in range(num_actors)]


def actor_hyperparams(hp: dict, epsilon: float) -> dict:
    """The agent's traced hyperparameters with a constant exploration rate ``epsilon``
    (epsilon_start = epsilon_end = epsilon; the schedule's shape is then irrelevant)."""
    out = dict(hp)
    for name in ("epsilon_start", "epsilon_end"):
        if name in out:
            out[name] = jnp.asarray(epsilon, jnp.float32)
    return out


def _ray():
    """The ray module (``qlearn.distributed.ray_runtime``); a one-line ConfigError naming
    ``distributed`` when it is not installed."""
    return ray_runtime.require("distributed", "apex")


_JAX_CACHE_OPTIONS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                      "jax_persistent_cache_min_entry_size_bytes")


def _jax_cache_options() -> dict:
    """The driver's persistent-compilation-cache settings, for its Ray processes."""
    return {name: getattr(jax.config, name) for name in _JAX_CACHE_OPTIONS}


def _apply_jax_options(options: dict | None) -> None:
    for name, value in (options or {}).items():
        if value is not None:
            jax.config.update(name, value)


def _stack_rows(rows: list[dict]) -> dict:
    return {name: np.stack([row[name] for row in rows]) for name in rows[0]}


def _cut_newest_row(buffer: uniform.ReplayBuffer, num_envs: int) -> uniform.ReplayBuffer:
    """Mark the newest ``num_envs`` slots ``last`` (no window continues past them); a
    no-op on an empty buffer. The discount is untouched, so the cut bootstraps."""
    capacity = buffer.capacity
    index = (buffer.position - 1 - jnp.arange(num_envs)) % capacity
    last = buffer.storage.last
    cut = last.at[index].set(jnp.where(buffer.size > 0, True, last[index]))
    return buffer.replace(storage=buffer.storage.replace(last=cut))


class ReplayShard:
    """One replay service: a ring buffer per actor, acceptance, counts and back-pressure.

    A plain class (tests use it in-process); ``ApexTrainer`` runs it as a Ray actor.

    Args:
      actor_ids: the actors that send here.
      agent: the agent (its ``sample(buffer, key, stride)`` draws n-step windows).
      num_envs: envs per actor (the stride of its buffer).
      capacity: slots per actor buffer (a multiple of num_envs).
      example_obs: one observation.
      gamma: the discount (float; traced in the compiled add).
      jax_options: jax.config settings to apply first (the driver's compilation cache).
    """

    def __init__(self, actor_ids, agent, num_envs: int, capacity: int, example_obs,
                 gamma: float, jax_options: dict | None = None):
        _apply_jax_options(jax_options)
        self.actor_ids = list(actor_ids)
        self.agent, self.num_envs = agent, num_envs
        self.replay = host.UniformReplay(agent, num_envs)
        example = jnp.asarray(example_obs)
        self.buffers = {a: self.replay.init(example, capacity, num_envs) for a in self.actor_ids}
        self.gamma = jnp.float32(gamma)
        self.incarnation = {a: -1 for a in self.actor_ids}
        self.next_sequence = {a: 0 for a in self.actor_ids}
        self.accepted_steps = 0
        self.accepted: list[tuple[int, int, int, int]] = []  # (actor, incarnation, seq, steps)
        self.rejected = 0  # duplicates and windows of an older incarnation
        self.dropped_at_stop = 0
        self.cuts = 0
        self.finished_return_sum, self.finished_count = 0.0, 0
        self.allowed_steps = math.inf
        self.stopping = False
        self.params_version, self.params_refs = -1, None
        self._add = jax.jit(self.replay.add_window, donate_argnums=0)
        self._cut = jax.jit(_cut_newest_row, static_argnums=1, donate_argnums=0)
        self._sample = jax.jit(self._sample_impl, static_argnums=2)

    # ----- actors' side ------------------------------------------------------------------
    def register(self, actor_id: int) -> int:
        """A (re)started actor announces itself; returns its incarnation (0, 1, ...).
        Its buffer's newest row is cut, so no window joins the old and new trajectories."""
        self.incarnation[actor_id] += 1
        self.next_sequence[actor_id] = 0
        if self.incarnation[actor_id] > 0:
            self.buffers[actor_id] = self._cut(self.buffers[actor_id], self.num_envs)
            self.cuts += 1
        return self.incarnation[actor_id]

    def add(self, window: dict, meta: dict) -> dict:
        """Store a window of rows [steps, num_envs] unless it was accepted before.

        ``meta``: actor_id, incarnation, sequence, finished_return_sum, finished_count.
        Returns {"accepted": bool, "params": (version, [ref]) of the newest published
        parameters, "ahead": env steps past the back-pressure bound (> 0: pause), "stop":
        the run is over}.
        """
        actor, incarnation, sequence = meta["actor_id"], meta["incarnation"], meta["sequence"]
        if self.stopping:  # the count is final: nothing more is stored or counted
            self.dropped_at_stop += 1
            return {"accepted": False, **self.status()}
        fresh = incarnation == self.incarnation[actor] and sequence >= self.next_sequence[actor]
        if fresh:
            if sequence > self.next_sequence[actor]:  # a window went missing: cut
                self.buffers[actor] = self._cut(self.buffers[actor], self.num_envs)
                self.cuts += 1
            self.buffers[actor] = self._add(self.buffers[actor], window, self.gamma)
            self.next_sequence[actor] = sequence + 1
            steps = int(np.shape(window["valid"])[0]) * self.num_envs
            self.accepted_steps += steps
            self.accepted.append((actor, incarnation, sequence, steps))
            self.finished_return_sum += float(meta["finished_return_sum"])
            self.finished_count += int(meta["finished_count"])
        else:
            self.rejected += 1
        # The newest parameters' reference rides along, so an actor's sync needs no call.
        return {"accepted": fresh, "params": (self.params_version, self.params_refs),
                **self.status()}

    def status(self) -> dict:
        return {"ahead": self.accepted_steps - self.allowed_steps, "stop": self.stopping}

    def params(self):
        """(version, [object ref]) of the newest published parameters."""
        return self.params_version, self.params_refs

    # ----- the learner's side ------------------------------------------------------------
    def set_params(self, version: int, refs) -> None:
        if version > self.params_version:
            self.params_version, self.params_refs = version, refs

    def stats(self, allowed_steps: float = math.inf) -> dict:
        """Counts since the last call (finished episodes) and totals; sets the bound."""
        self.allowed_steps = allowed_steps
        out = {"accepted_steps": self.accepted_steps, "size": self.size(),
               "finished_return_sum": self.finished_return_sum,
               "finished_count": self.finished_count, "rejected": self.rejected}
        self.finished_return_sum, self.finished_count = 0.0, 0
        return out

    def size(self) -> int:
        return int(sum(int(b.size) for b in self.buffers.values()))

    def _sample_impl(self, buffers, key, num_batches: int):
        """num_batches batches; each slot from an actor's buffer in proportion to its size."""
        choose_key, *actor_keys = jax.random.split(key, len(buffers) + 1)
        per_actor = [jax.vmap(lambda k, b=b: self.agent.sample(b, k, self.num_envs))(
            jax.random.split(k, num_batches)) for b, k in zip(buffers, actor_keys)]
        stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *per_actor)  # [A, M, B..]
        sizes = jnp.stack([b.size for b in buffers]).astype(jnp.float32)
        return _choose(stacked, sizes, choose_key)

    def sample(self, num_batches: int, key, allowed_steps: float = math.inf):
        """(batches [num_batches, batch, ...] as numpy, or None while empty; stats)."""
        stats = self.stats(allowed_steps)
        if stats["size"] == 0:
            return None, stats
        batches = self._sample([self.buffers[a] for a in self.actor_ids], key, num_batches)
        return jax.device_get(batches), stats

    def stop(self) -> int:
        """Accept nothing more; returns the final count of accepted env steps."""
        self.stopping = True
        return self.accepted_steps

    def report(self) -> dict:
        """Everything counted, for the driver's summary and the tests."""
        return {"accepted": list(self.accepted), "accepted_steps": self.accepted_steps,
                "rejected": self.rejected, "dropped_at_stop": self.dropped_at_stop,
                "cuts": self.cuts,
                "incarnation": dict(self.incarnation), "size": self.size()}

    def storage(self, actor_id: int):
        """The actor's buffer as numpy (tests)."""
        return jax.device_get(self.buffers[actor_id])


def _choose(stacked, sizes, key):
    """Per slot of [S, M, B, ...] pick source s with probability sizes[s] / sum; -> [M, B, ...]."""
    num_sources = sizes.shape[0]
    leaf = jax.tree_util.tree_leaves(stacked)[0]
    if num_sources == 1:
        return jax.tree_util.tree_map(lambda x: x[0], stacked)
    m, b = leaf.shape[1], leaf.shape[2]
    logits = jnp.where(sizes > 0, jnp.log(jnp.maximum(sizes, 1.0)), -jnp.inf)
    source = jax.random.categorical(key, logits, shape=(m, b))
    rows, cols = jnp.arange(m)[:, None], jnp.arange(b)[None, :]
    return jax.tree_util.tree_map(lambda x: x[source, rows, cols], stacked)


class Actor:
    """One Ape-X actor: a ``host.HostTrainer`` on its own vector env, acting with a local
    copy of the parameters and its own epsilon; see the module docstring.

    Runs as a Ray actor (``shard``: the replay shard's handle or Ray actor name); ``run``
    loops until the shard says stop.
    """

    def __init__(self, actor_id: int, agent_config, train_config, env, epsilon: float,
                 apex: ApexConfig, shard, jax_options: dict | None = None):
        _apply_jax_options(jax_options)
        ray = _ray()
        if isinstance(shard, str):  # the shard's actor name (see ApexTrainer.init)
            shard = ray.get_actor(shard)
        self.actor_id, self.apex, self.shard = actor_id, apex, shard
        self.incarnation = ray.get(shard.register.remote(actor_id))
        seed = int(np.random.SeedSequence([train_config.seed, actor_id, self.incarnation])
                   .generate_state(1)[0] % (2**31 - 1))
        # The actor keeps no replay and evaluates nothing: minimal sizes for those.
        config = dataclasses.replace(train_config, seed=seed, num_eval_episodes=1,
                                     num_heldout_states=1)
        self.trainer = host.HostTrainer(
            dataclasses.replace(agent_config, buffer_size=agent_config.batch_size), config,
            env, replay="uniform")
        self.hp = actor_hyperparams(agent_hyperparams(agent_config), epsilon)
        self.state = self.trainer.init(self.hp)
        self.state.buffer = None
        self.params_version = -1
        self.sequence = 0
        self.sent_steps = 0
        self._sync_params(ray)

    def _sync_params(self, ray, newest=None) -> None:
        """Adopt the newest published parameters; ``newest``: (version, [ref]) from an add's
        reply, else asked of the shard."""
        version, refs = newest if newest is not None else ray.get(self.shard.params.remote())
        if refs is not None and version > self.params_version:
            params = jax.tree_util.tree_map(jnp.asarray, ray.get(refs[0]))
            self.state.agent = self.state.agent.replace(params=params)
            self.params_version = version

    def run(self) -> dict:
        """Step, ship windows and pull parameters until the run stops. Returns counts."""
        ray = _ray()
        inflight = collections.deque()
        state, period = self.state, self.apex.param_sync_period
        self.started, self.waited = None, 0.0
        newest = None  # (version, [ref]) of the newest parameters, from the last reply
        while True:
            if self.sequence == 1:  # timed from the first window on (compiling excluded)
                self.started, self.sent_at_start = time.perf_counter(), self.sent_steps
                self.waited = 0.0
            before = state.step
            rows = [self.trainer._vector_step(state, self.hp)
                    for _ in range(self.apex.window_steps)]
            meta = {"actor_id": self.actor_id, "incarnation": self.incarnation,
                    "sequence": self.sequence,
                    "finished_return_sum": state.finished_return_sum,
                    "finished_count": state.finished_count}
            state.finished_return_sum, state.finished_count = 0.0, 0
            inflight.append(self.shard.add.remote(_stack_rows(rows), meta))
            self.sequence += 1
            self.sent_steps += state.step - before
            if state.step // period > before // period:
                self._sync_params(ray, newest)
            waiting = time.perf_counter()
            while len(inflight) >= self.apex.max_inflight_windows:
                reply = ray.get(inflight.popleft())
                newest = reply.get("params", newest)
                while reply["ahead"] > 0 and not reply["stop"]:
                    time.sleep(0.005)
                    reply = ray.get(self.shard.status.remote())
                if reply["stop"]:
                    return self.summary()
            self.waited += time.perf_counter() - waiting

    def summary(self) -> dict:
        """Windows and env steps sent by this incarnation; from its first window on, the
        steps sent, the seconds running and the seconds waited on acknowledgements and
        back-pressure; the version of the parameters it acts with."""
        timed = self.started is not None
        return {"actor_id": self.actor_id, "incarnation": self.incarnation,
                "windows": self.sequence, "sent_steps": self.sent_steps,
                "timed_steps": self.sent_steps - self.sent_at_start if timed else 0,
                "seconds": time.perf_counter() - self.started if timed else 0.0,
                "waited_seconds": self.waited, "params_version": self.params_version}


@dataclasses.dataclass
class ApexState:
    """The driver's side of a run: the learner's arrays and the counters."""

    agent: Any
    key: jax.Array
    step: int  # env steps of accepted windows
    heldout_obs: jax.Array
    best_params: Any
    best_eval_return: jax.Array
    updates: int = 0
    published: int = 0
    finished_return_sum: float = 0.0
    finished_count: int = 0
    loss_sum: Any = 0.0
    loss_count: int = 0
    evaluations: int = 0
    pending: Any = None  # sample requests in flight
    last_progress: float = 0.0


class ApexTrainer:
    """An Ape-X run: the driver holds the learner and speaks the host loop's trainer
    interface (``init``, ``chunk_plans``, ``chunk``, ``view``), so ``host.run`` and the
    API's run folder drive it unchanged. See the module docstring.

    Args:
      agent_config, train_config: validated configs (host loop).
      apex: ApexConfig (validated).
      env: None (``train_config.env``), a Gymnasium id or an env factory (picklable).
    """

    def __init__(self, agent_config, train_config, apex: ApexConfig, env=None):
        self.agent_config, self.train_config, self.apex = agent_config, train_config, apex
        self.source = train_config.env if env is None else env
        # The driver's own HostTrainer evaluates, holds the held-out states and builds
        # the agent; its replay is never used, so it is made minimal.
        self.local = host.HostTrainer(
            dataclasses.replace(agent_config, buffer_size=agent_config.batch_size),
            train_config, env, replay="uniform")
        self.agent = self.local.agent
        self.hp = self.local.hp  # the agent's traced hyperparameters (host.run reads them)
        self.observation_shape = self.local.observation_shape
        self.window_env_steps = apex.window_steps * train_config.num_envs
        self.iteration_steps = self.window_env_steps
        self.epsilons = actor_epsilons(apex.num_actors, apex.apex_epsilon, apex.apex_alpha)
        self._learn = jax.jit(self._learn_impl)
        self._update_target = jax.jit(self.agent.update_target)
        self.actors, self.shards, self.run_refs = [], [], []
        self._ray_started = False
        self.final_report = None  # after stop(): the shards' and actors' reports
        self.learner_updates = 0  # gradient steps done, as of the last chunk
        self._frozen = None

    # ----- the trainer interface of host.run ---------------------------------------------
    def chunk_plans(self, step: int):
        return common.chunk_plans(self.train_config, self.iteration_steps, step)

    def init(self, hp) -> ApexState:
        """Start Ray (unless running), the replay shards and the actors."""
        ray = _ray()
        apex, c = self.apex, self.train_config
        local = self.local.init(hp)
        if ray_runtime.connect("distributed", "apex", apex.ray_address,
                               num_cpus=apex.num_actors + apex.num_replay_shards,
                               log_to_driver=False):
            self._ray_started = True
        capacity = sub_buffer_capacity(self.agent_config.buffer_size, apex.num_actors,
                                       c.num_envs)
        shard_cls = ray.remote(num_cpus=1, max_restarts=0)(ReplayShard)
        self.shard_of = [i % apex.num_replay_shards for i in range(apex.num_actors)]
        self.shard_actors = [[i for i in range(apex.num_actors) if self.shard_of[i] == j]
                             for j in range(apex.num_replay_shards)]
        # Named, so that actors are given a name, not a handle: Ray cannot promise to
        # restart an actor whose constructor arguments live in its object store, which
        # an actor handle does (ray-project/ray#53727).
        run_id = uuid.uuid4().hex[:12]
        self.shard_names = [f"qlearn-apex-{run_id}-shard-{j}"
                            for j in range(apex.num_replay_shards)]
        self.shards = [shard_cls.options(name=name).remote(
            ids, self.agent, c.num_envs, capacity, np.asarray(local.obs[0]),
            float(hp["gamma"]), _jax_cache_options())
            for name, ids in zip(self.shard_names, self.shard_actors)]
        state = ApexState(agent=local.agent, key=local.key, step=0,
                          heldout_obs=local.heldout_obs, best_params=local.agent.params,
                          best_eval_return=local.best_eval_return,
                          last_progress=time.monotonic())
        self._publish(state, force=True)
        actor_cls = ray.remote(num_cpus=1, max_restarts=apex.max_actor_restarts,
                               max_task_retries=-1)(Actor)
        self.actors = [actor_cls.remote(i, self.agent_config, c, self.source, self.epsilons[i],
                                        apex, self.shard_names[self.shard_of[i]],
                                        _jax_cache_options())
                       for i in range(apex.num_actors)]
        self.run_refs = [actor.run.remote() for actor in self.actors]
        return state

    def chunk(self, state: ApexState, hp, plan):
        """Learn until the counter reaches the plan's end and every update due is done,
        then evaluate if due.

        The counter moves in whole windows and actors keep stepping while the driver
        evaluates, so a chunk may end past its planned step (by at most about
        ``max_lag_steps`` plus the windows in flight); ``metrics["step"]`` is the true
        count.
        """
        start, num_iterations, evaluate = plan
        planned_end = start + num_iterations * self.iteration_steps
        end = max(planned_end, state.step)
        target = None  # updates to finish the chunk with, fixed once the end is reached
        while True:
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
                self._learn_step(state, hp)
            elif target is not None:
                break
            else:
                before = state.step
                self._absorb(state, _ray().get([s.stats.remote(a) for s, a in
                                                zip(self.shards, self._allowed(state))]))
                if state.step == before:
                    if time.monotonic() - state.last_progress > STALL_TIMEOUT_S:
                        raise RuntimeError(f"apex: no window accepted for {STALL_TIMEOUT_S} s "
                                           f"(step {state.step})")
                    time.sleep(_POLL_S)
        if planned_end >= self.train_config.total_steps:  # the run's last chunk
            self.stop()
        self.learner_updates = state.updates
        return state, self.local.chunk_metrics(state, hp, evaluate, self.epsilons[0])

    def view(self, state: ApexState) -> host.HostView:
        return self.local.view(state)

    def params_template(self):
        return self.local.params_template()

    def evaluate_seeds(self, params, seed: int):
        return self.local.evaluate_seeds(params, seed)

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
        state.finished_return_sum += sum(s["finished_return_sum"] for s in stats)
        state.finished_count += sum(s["finished_count"] for s in stats)

    def _learn_step(self, state: ApexState, hp) -> None:
        ray = _ray()
        refs = state.pending if state.pending is not None else self._request(state)
        state.pending = None
        replies = ray.get(refs)
        self._absorb(state, [stats for _, stats in replies])
        if any(batches is None for batches, _ in replies):  # a shard is still empty
            time.sleep(_POLL_S)
            return
        m = self.apex.updates_per_call
        # Next batches in flight while this update runs.
        if self._due(state.step) - state.updates >= 2 * m:
            state.pending = self._request(state)
        sizes = np.asarray([stats["size"] for _, stats in replies], np.float32)
        stacked = jax.tree_util.tree_map(lambda *x: np.stack(x), *[b for b, _ in replies])
        state.key, choose_key = jax.random.split(state.key)
        state.agent, loss_sum = self._learn(state.agent, hp, stacked, sizes, choose_key)
        covered_before = self._covered(state.updates)
        state.updates += m
        state.loss_sum = state.loss_sum + loss_sum
        state.loss_count += m
        # The target update fires by the learner's clock (the env steps its updates stand
        # for), not the accepted count: while actors wait on back-pressure the count stands
        # still but the learner goes on, as the host loop's updates and steps go together.
        period = self.agent_config.target_update_period
        if self._covered(state.updates) // period > covered_before // period:
            state.agent = self._update_target(state.agent, hp)
        self._publish(state)

    def _covered(self, updates: int) -> int:
        """The env steps ``updates`` gradient steps stand for at the config's ratio:
        learning_starts + updates x train_period / num_gradient_steps."""
        c = self.agent_config
        return c.learning_starts + updates * c.train_period // c.num_gradient_steps

    def _learn_impl(self, agent_state, hp, stacked, sizes, key):
        """``updates_per_call`` gradient steps (a scan) on batches [S, M, B, ...]."""
        batches = _choose(stacked, sizes, key)

        def one(carry, batch):
            agent_state, loss_sum = carry
            agent_state, loss = self.agent.update(agent_state, hp, batch)
            return (agent_state, loss_sum + loss), None

        (agent_state, loss_sum), _ = jax.lax.scan(
            one, (agent_state, jnp.zeros((), jnp.float32)), batches)
        return agent_state, loss_sum

    def _publish(self, state: ApexState, force: bool = False) -> None:
        version = state.updates // self.apex.publish_period
        if not force and version <= state.published:
            return
        ray = _ray()
        ref = ray.put(jax.device_get(state.agent.params))
        ray.get([shard.set_params.remote(version, [ref]) for shard in self.shards])
        state.published = version

    def _check_actors(self) -> None:
        """Raise if an actor's run ended with an error (its restarts used up)."""
        ray = _ray()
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
        ray = _ray()
        total = self._freeze()
        ready, _ = ray.wait(self.run_refs, num_returns=len(self.run_refs), timeout=30)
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
            ray = _ray()
            self._frozen = sum(ray.get([shard.stop.remote() for shard in self.shards]))
        return self._frozen

    def close(self) -> None:
        try:
            self.stop()
        finally:
            self.local.close()
            if self._ray_started:
                _ray().shutdown()
                self._ray_started = False


def make_trainer(agent_config, train_config, apex: ApexConfig, env=None) -> ApexTrainer:
    """Validate and build an Ape-X run (Ray is needed from here on)."""
    validate(apex, agent_config, train_config)
    host.validate(agent_config, train_config, env)
    _ray()
    ray_runtime.check_address(ray_runtime.address_or_env(apex.ray_address))
    return ApexTrainer(agent_config, train_config, apex, env)
