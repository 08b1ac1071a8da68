"""The loop skeleton: what every training loop shares, written once.

A run is a sequence of *iterations* (``num_envs x collect_steps`` env steps of collection,
then the gradient steps due and a target update when due) grouped into *chunks* (to the
next evaluation or checkpoint; ``chunk_plans``). Every loop (``jax_native``: gymnax envs,
the whole run compiled; ``host``: Gymnasium envs stepped in Python;
``qlearn.distributed.apex``: actors on Ray) subclasses ``interfaces.Trainer`` and keeps
only what is its own: where the environments step. The bookkeeping between evaluations (held-out
states, best parameters, finished-episode and loss accumulators), the evaluation metrics,
the divergence check and the gradient-step scan are here; the interfaces (``Agent``,
``Trainer`` and its chunk-by-chunk ``run``) are in ``qlearn.loops.interfaces``. Counts
are in environment steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from qlearn.agents.algorithms import algorithm_of
from qlearn.errors import INT32_MAX, TrainingDiverged, require
from qlearn.replay import prioritized

OVERESTIMATION_METRICS = ("q_estimate", "true_return", "overestimation", "start_q",
                          "start_return", "start_overestimation")
EVALUATION_METRICS = ("eval_return_mean", "eval_return_std", "train_episode_return",
                      "avg_max_q", "loss", *OVERESTIMATION_METRICS)

# XLA options for a program that runs once per run (its init: networks, optimiser,
# replay, held-out states): no backend optimisation. On this 2-core CPU CartPole's init
# then compiles in 0.8 s instead of 1.9 s, and its first call (trace, compile, run) takes
# 1.2 s instead of 2.0 s (Breakout-MinAtar's: 1.5 s instead of 2.8 s). The chunk
# program, which runs for the whole run, keeps XLA's defaults.
RUN_ONCE_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


# ----- sizes and the chunk plan -----------------------------------------------------------
# The most env steps one chunk runs before it returns to the driver (a chunk ends at the
# first iteration boundary at or past a multiple of it too), so that a signal, a
# checkpoint and the progress bar never wait for long: a chunk that neither evaluates nor
# checkpoints changes nothing in the state but where it stops (resume stays exact).
MAX_CHUNK_STEPS = 20_000
# The wall-clock seconds a chunk aims at (``chunk_limit``): a slow env or network (MinAtar,
# Atari, a loaded machine) gets shorter chunks, so that SIGINT/SIGTERM is answered within
# about this long plus the checkpoint's write, whatever one env step costs.
CHUNK_SECONDS = 0.5


@dataclass(frozen=True)
class IterationSizes:
    """How one iteration is sized (env steps unless said otherwise).

    Attributes:
      collect_steps: vector steps of collection per iteration (max(1, train_period //
        num_envs)).
      iteration_steps: env steps per iteration (num_envs x collect_steps).
      updates_per_iteration: gradient steps per iteration (num_gradient_steps per
        train_period env steps, at least num_gradient_steps).
    """

    collect_steps: int
    iteration_steps: int
    updates_per_iteration: int


def over_seeds(fn: Callable, num_seeds: int, in_axes: tuple) -> Callable:
    """``jax.vmap(fn, in_axes)`` over the leading seed axis (``in_axes``: 0 or None per
    positional argument). With one seed, ``fn`` itself on the arguments without their
    seed axis, the axis put back on every output: the same values and layout, but an
    unbatched program, which XLA's CPU backend runs faster (figures: the benchmarks
    page). The two differ in floating-point rounding, so a one-seed run is not
    bit-identical to seed 0 of a vmapped run (nor is a run vmapped over one seed), while
    vmapped runs of 2 and 3 seeds agree on seed 0 bit for bit."""
    if num_seeds != 1:
        return jax.vmap(fn, in_axes=in_axes)

    def one(*args):
        args = [jax.tree.map(lambda x: x[0], arg) if axis == 0 else arg
                for arg, axis in zip(args, in_axes, strict=True)]
        return jax.tree.map(lambda x: x[None], fn(*args))

    return one


def iteration_sizes(agent_config, num_envs: int) -> IterationSizes:
    """The iteration of an agent config collecting with ``num_envs`` envs: for replay
    agents as above; for on-policy ones (PQN) one rollout of ``rollout_steps`` vector
    steps and its num_epochs x num_minibatches updates."""
    if not algorithm_of(agent_config).replay:  # RolloutOptions
        steps = agent_config.rollout_steps
        return IterationSizes(steps, num_envs * steps,
                              agent_config.num_epochs * agent_config.num_minibatches)
    collect_steps = max(1, agent_config.train_period // num_envs)
    iteration_steps = num_envs * collect_steps
    updates = agent_config.num_gradient_steps * max(
        1, iteration_steps // agent_config.train_period)
    return IterationSizes(collect_steps, iteration_steps, updates)


def total_updates(agent_config, train_config, sizes: IterationSizes) -> int:
    """Gradient steps of the whole run (the length of a linear step-size decay): every
    iteration's updates, less those of the iterations before ``learning_starts``."""
    iterations = final_step(train_config, sizes.iteration_steps) // sizes.iteration_steps
    waiting = agent_config.learning_starts // sizes.iteration_steps
    return max(1, (iterations - waiting) * sizes.updates_per_iteration)


def validate_sizes(agent_config, train_config) -> None:
    """The checks that tie the agent's counts to the run's envs; one-line ConfigError."""
    num_envs = train_config.num_envs
    check_final_step(train_config, iteration_sizes(agent_config, num_envs).iteration_steps)
    if not algorithm_of(agent_config).replay:  # on-policy (PQN): minibatches of a rollout
        size = num_envs * agent_config.rollout_steps
        require(size % agent_config.num_minibatches == 0, "num_minibatches",
                agent_config.num_minibatches,
                f"must divide num_envs x rollout_steps ({num_envs} x "
                f"{agent_config.rollout_steps} = {size})")
        require(agent_config.norm != "batch_norm"
                or size // agent_config.num_minibatches >= 2, "num_minibatches",
                agent_config.num_minibatches, "leaves minibatches of one transition, which "
                "batch_norm cannot normalise (needs num_envs x rollout_steps / "
                "num_minibatches >= 2)")
        return
    n_step = agent_config.n_step  # ReplayOptions (QT-Opt: 1)
    require(agent_config.buffer_size >= num_envs * n_step, "buffer_size",
            agent_config.buffer_size, f"must be >= num_envs * n_step ({num_envs} * {n_step})")
    period = agent_config.train_period
    require(period % num_envs == 0 if period >= num_envs else num_envs % period == 0,
            "train_period", period, f"must be a multiple of num_envs ({num_envs}) or divide it")


def check_final_step(train_config, iteration_steps: int) -> None:
    """The run's last env step (total_steps rounded up to an iteration) fits the int32
    step counter; one-line ConfigError."""
    last = final_step(train_config, iteration_steps)
    require(last <= INT32_MAX, "total_steps", train_config.total_steps,
            f"must be at most {INT32_MAX - iteration_steps + 1} (the run ends at env step "
            f"{last}, past what the int32 step counter holds)")


def final_step(train_config, iteration_steps: int) -> int:
    """The env step a run ends at: the first iteration boundary at or past total_steps."""
    return -(-train_config.total_steps // iteration_steps) * iteration_steps


def chunk_plans(train_config, iteration_steps: int, step: int,
                max_chunk_steps: int | None = None) -> list[tuple[int, int, bool]]:
    """The chunks of a run from ``step`` on, as (start step, iterations, evaluate?).

    A chunk runs to the first iteration boundary (a multiple of ``iteration_steps``) at or
    past the next multiple of eval_period, checkpoint_period or ``max_chunk_steps``
    (default ``MAX_CHUNK_STEPS``) (or total_steps); it evaluates if it crossed a multiple of eval_period or ends the run.
    Computed on the host, so a compiled loop's control flow never depends on per-seed
    values; the boundaries depend only on the step, so a run resumed at any of them
    continues with the same chunks. The last chunk ends at ``final_step``.
    """
    plans = []
    while step < train_config.total_steps:
        plans.append(next_chunk(train_config, iteration_steps, step, max_chunk_steps))
        step += plans[-1][1] * iteration_steps
    return plans


def next_chunk(train_config, iteration_steps: int, step: int,
               max_chunk_steps: int | None = None,
               stop_at: int = 0) -> tuple[int, int, bool]:
    """The first of ``chunk_plans(train_config, iteration_steps, step, max_chunk_steps)``
    (``step`` before total_steps), ending by the first iteration boundary at or past
    ``stop_at`` too where that is still ahead."""
    c, size = train_config, iteration_steps
    max_chunk_steps = MAX_CHUNK_STEPS if max_chunk_steps is None else max_chunk_steps
    end = min([(step // period + 1) * period for period in (
        c.eval_period, c.checkpoint_period, max_chunk_steps)] + [c.total_steps] +
        ([stop_at] if stop_at > step else []))
    new_step = -(-end // size) * size
    evaluate = new_step // c.eval_period > step // c.eval_period or new_step >= c.total_steps
    return step, (new_step - step) // size, evaluate


def chunk_limit(iteration_steps: int, iterations: int, seconds: float,
                target: float | None = None) -> int:
    """The ``max_chunk_steps`` for the next chunk after one of ``iterations`` iterations
    took ``seconds``: as many whole iterations as fit in ``target`` (default
    ``CHUNK_SECONDS``) at that pace, at least one, at most ``MAX_CHUNK_STEPS``. Where a
    chunk ends changes no result (see ``MAX_CHUNK_STEPS``), so a pace measured on this
    machine may set it."""
    target = CHUNK_SECONDS if target is None else target
    per_iteration = max(seconds, 1e-9) / max(iterations, 1)
    fit = int(target / per_iteration) * iteration_steps
    return int(min(MAX_CHUNK_STEPS, max(iteration_steps, fit)))


def crossed(step_before, step_after, period):
    """Whether the step counter crossed a multiple of ``period`` (an interval is due);
    Python ints or traced scalars."""
    return step_after // period > step_before // period


def update_target_if(agent, agent_state, hyperparams, due):
    """The agent's target update where ``due`` (a traced bool), its state as it is
    otherwise: a ``lax.cond`` over the agent's state alone, so one compiled program serves
    both (the replay buffer stays out of the conditional)."""
    return jax.lax.cond(due, lambda a: agent.update_target(a, hyperparams), lambda a: a,
                        agent_state)


# ----- the gradient steps -----------------------------------------------------------------
def gradient_steps(agent, agent_state, hyperparams, inputs, make_batch: Callable,
                   max_unrolled: int = 0):
    """One ``agent.update`` per leading entry of ``inputs`` (sample keys, or batches).

    Args:
      agent: the agent.
      agent_state: its state.
      hyperparams: its traced floats.
      inputs: a pytree whose leaves have a leading axis of length U (the updates).
      make_batch: input entry -> the batch of one update (e.g. a replay sample).
      max_unrolled: up to this many updates are traced one after another instead of
        scanned (XLA on CPU copies a replay buffer into any loop that reads it).
    Returns:
      (agent state, the sums over the U updates of their stats, ``UPDATE_STATS``).
    """
    def one(carry, entry):
        state, sums = carry
        state, stats = agent.update(state, hyperparams, make_batch(entry))
        return (state, add_stats(sums, stats)), None

    carry = (agent_state, zero_stats())
    count = jax.tree_util.tree_leaves(inputs)[0].shape[0]
    if count <= max_unrolled:
        for i in range(count):
            carry, _ = one(carry, jax.tree_util.tree_map(lambda x: x[i], inputs))
    else:
        carry, _ = jax.lax.scan(one, carry, inputs)
    return carry


def replay_gradient_steps(agent, agent_state, buffer, hyperparams, keys, sample: Callable,
                          step, max_unrolled: int = 0):
    """The gradient steps of a replay agent, one per key [U, 2]; with a prioritised
    buffer (``qlearn.replay.prioritized``) each samples with the importance exponent of
    env step ``step`` and writes its windows' new priorities back before the next.

    Args:
      sample: (buffer, key, beta) -> a batch (beta None for a uniform buffer).
      max_unrolled: as ``gradient_steps``.
    Returns:
      (agent state, buffer, the sums of the U updates' stats); only the priorities of
      the buffer change.
    """
    if not prioritized.is_prioritized(buffer):
        agent_state, sums = gradient_steps(agent, agent_state, hyperparams, keys,
                                           lambda k: sample(buffer, k, None), max_unrolled)
        return agent_state, buffer, sums
    beta = agent.importance_exponent(hyperparams, step)

    def one(carry, key):
        state, tree, max_priority, sums = carry
        current = buffer.replace(tree=tree, max_priority=max_priority)
        batch = sample(current, key, beta)
        state, stats, priorities = agent.update_with_priorities(state, hyperparams, batch)
        current = prioritized.update_priorities(current, batch.indices, priorities)
        return (state, current.tree, current.max_priority, add_stats(sums, stats)), None

    carry = (agent_state, buffer.tree, buffer.max_priority, zero_stats())
    if keys.shape[0] <= max_unrolled:
        for i in range(keys.shape[0]):
            carry, _ = one(carry, keys[i])
    else:
        carry, _ = jax.lax.scan(one, carry, keys)
    agent_state, tree, max_priority, sums = carry
    return agent_state, buffer.replace(tree=tree, max_priority=max_priority), sums


# ----- what a gradient step reports -------------------------------------------------------
# Every agent's update returns these (means over its batch); the loops sum them.
UPDATE_STATS = ("loss", "abs_td")


def zero_stats() -> dict:
    """The sums of no update's stats."""
    return {name: jnp.zeros((), jnp.float32) for name in UPDATE_STATS}


def add_stats(sums: dict, stats: dict) -> dict:
    """``sums`` plus one update's ``stats``."""
    return {name: sums[name] + stats[name] for name in UPDATE_STATS}


# ----- what is kept between evaluations ---------------------------------------------------
@struct.dataclass
class Bookkeeping:
    """The state every loop keeps between evaluations (one seed; traced arrays in the
    JAX-native loop, host numbers where the host counts).

    Attributes:
      heldout_obs: [num_heldout_states, *obs_shape] states visited by a uniform random
        policy before learning, on which the mean max-Q is tracked (Mnih et al. 2013).
      best_params: online parameters at the best greedy evaluation so far.
      best_eval_return: that evaluation's mean return (-inf before the first).
      finished_return_sum: sum of the returns of the training episodes finished since
        the last evaluation.
      finished_count: how many training episodes finished since the last evaluation.
      loss_sum: sum of the gradient steps' losses since the last evaluation.
      abs_td_sum: sum of their mean |TD errors|.
      loss_count: gradient steps since the last evaluation.
      evaluations: evaluations so far.
    """

    heldout_obs: Any
    best_params: Any
    best_eval_return: Any
    finished_return_sum: Any
    finished_count: Any
    loss_sum: Any
    loss_count: Any
    abs_td_sum: Any
    evaluations: Any


def new_bookkeeping(params, heldout_obs) -> Bookkeeping:
    """The bookkeeping of a fresh run (float32 zeros, best return -inf)."""
    zero = jnp.zeros((), jnp.float32)
    return Bookkeeping(heldout_obs=heldout_obs, best_params=params,
                       best_eval_return=jnp.float32(-jnp.inf), finished_return_sum=zero,
                       finished_count=zero, loss_sum=zero, loss_count=zero,
                       abs_td_sum=zero, evaluations=jnp.zeros((), jnp.int32))


def count_episodes(book: Bookkeeping, return_sum, count) -> Bookkeeping:
    """Add finished training episodes (their summed return and their number)."""
    return book.replace(finished_return_sum=book.finished_return_sum + return_sum,
                        finished_count=book.finished_count + count)


def count_losses(book: Bookkeeping, sums: dict, count) -> Bookkeeping:
    """Add the summed stats (``UPDATE_STATS``) of ``count`` gradient steps."""
    return book.replace(loss_sum=book.loss_sum + sums["loss"],
                        abs_td_sum=book.abs_td_sum + sums["abs_td"],
                        loss_count=book.loss_count + count)


def update_totals(book: Bookkeeping) -> tuple:
    """What ``training_metrics`` measures a chunk from: the sums so far."""
    return book.loss_sum, book.abs_td_sum, book.loss_count


def training_metrics(before: tuple, book: Bookkeeping) -> dict:
    """The gradient steps of one chunk, from ``update_totals`` at its start and the
    bookkeeping at its end (before an evaluation resets it): "train_loss" and
    "train_abs_td" (their means, NaN without updates) and "updates" (how many)."""
    loss, abs_td, count = (jnp.asarray(after, jnp.float32) - jnp.asarray(start, jnp.float32)
                           for start, after in zip(before, update_totals(book)))
    some = count > 0
    return {"train_loss": jnp.where(some, loss / jnp.maximum(count, 1), jnp.nan),
            "train_abs_td": jnp.where(some, abs_td / jnp.maximum(count, 1), jnp.nan),
            "updates": count}


def close_evaluation(book: Bookkeeping, params, returns, heldout_q):
    """An evaluation's metrics; keeps the best parameters and resets the accumulators.

    Args:
      book: the bookkeeping since the last evaluation.
      params: the online parameters just evaluated.
      returns: [episodes] their greedy undiscounted returns.
      heldout_q: [num_heldout_states] their max-Q values on the held-out states.
    Returns:
      (new bookkeeping, metrics with every name of EVALUATION_METRICS; the
      over-estimation ones NaN).
    """
    nan = jnp.float32(jnp.nan)
    finished_count = jnp.asarray(book.finished_count, jnp.float32)
    loss_count = jnp.asarray(book.loss_count, jnp.float32)
    mean = jnp.mean(returns)
    metrics = {
        "eval_return_mean": mean,
        "eval_return_std": jnp.std(returns),
        "train_episode_return": jnp.where(
            finished_count > 0,
            jnp.asarray(book.finished_return_sum, jnp.float32) / jnp.maximum(finished_count, 1),
            nan),
        "avg_max_q": jnp.mean(heldout_q),
        "loss": jnp.where(loss_count > 0, jnp.asarray(book.loss_sum, jnp.float32)
                          / jnp.maximum(loss_count, 1), nan),
        **{name: nan for name in OVERESTIMATION_METRICS},
    }
    improved = mean > book.best_eval_return  # the first best is kept on ties
    best_params = jax.tree_util.tree_map(lambda new, old: jnp.where(improved, new, old),
                                         params, book.best_params)
    zero = jnp.zeros((), jnp.float32)
    book = book.replace(best_params=best_params,
                        best_eval_return=jnp.where(improved, mean, book.best_eval_return),
                        finished_return_sum=zero, finished_count=zero, loss_sum=zero,
                        loss_count=zero, abs_td_sum=zero, evaluations=book.evaluations + 1)
    return book, metrics


def skipped_metrics() -> dict:
    """The metrics of a chunk that did not evaluate: all NaN."""
    return {name: jnp.float32(jnp.nan) for name in EVALUATION_METRICS}


def all_finite(loss_sum, params):
    """False once the loss sum or any parameter is NaN or infinite."""
    return jnp.logical_and(
        jnp.isfinite(loss_sum),
        jnp.all(jnp.array([jnp.all(jnp.isfinite(leaf))
                           for leaf in jax.tree_util.tree_leaves(params)])))


def check_finite(metrics: dict, step: int, last_checkpoint) -> None:
    """Raise TrainingDiverged naming the first non-finite quantity of any seed.

    ``metrics``: a chunk's metrics, arrays of shape [num_seeds].
    """
    checks = [("the loss or the parameters", ~np.asarray(metrics["finite"]))]
    if np.asarray(metrics["evaluated"]).any():
        checks.append(("the Q-values (avg_max_q)", ~np.isfinite(metrics["avg_max_q"])))
    for quantity, bad in checks:
        if bad.any():
            raise TrainingDiverged(step, quantity, int(np.argmax(bad)), last_checkpoint)
