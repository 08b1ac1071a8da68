"""Ape-X with prioritised replay, in-process (no Ray): the windows an actor's rows
complete are the ones replay stores at those slots, the actor's priorities land on them,
a shard draws across its actors' buffers in proportion to priority, and the learner's
late priority updates skip the slots rewritten since their draw."""

import jax
import numpy as np
import pytest

from qlearn.agents import dqn
from qlearn.distributed import apex_sampling, apex_workers
from qlearn.loops import host_replay
from qlearn.replay import prioritized
from test_apex_shard import NUM_ENVS, FakeActor

GAMMA = 0.9


def _agent(n_step=3, batch_size=64):
    config = dqn.DQNConfig(n_step=n_step, batch_size=batch_size, gamma=GAMMA,
                           prioritized_replay=True)
    return dqn.DQN(config, 2)


def _shard(capacity=48, n_step=3):
    return apex_workers.ReplayShard([0, 1], _agent(n_step), NUM_ENVS, capacity,
                                    np.zeros(4, np.float32), GAMMA)


@pytest.mark.edge
def test_completed_windows_are_the_windows_replay_stores_at_their_start_slots():
    # Rows [L = 7, 2 envs] of episodes that end (terminate or truncate) at random steps;
    # window k of env e starts at row k: replay wrote that row to slot k * 2 + e, and
    # its n = 3 steps are the slots 2 apart, cut after a row marked last.
    actor = FakeActor(0, 3, window_steps=7)
    rows, _ = actor.window(0)
    windows, whole = host_replay.completed_windows(rows, 3, GAMMA)
    assert windows.transitions.obs.shape == (5 * NUM_ENVS, 3, 4) and bool(np.all(whole))
    replay = host_replay.UniformReplay(_agent(), NUM_ENVS)
    buffer = replay.add_window(replay.init(np.zeros(4, np.float32), 48, NUM_ENVS), rows, GAMMA)
    stored = jax.device_get(buffer.replay.storage)
    for start in range(5 * NUM_ENVS):
        slots = start + NUM_ENVS * np.arange(3)
        for name in ("obs", "action", "reward", "discount", "next_obs", "last"):
            np.testing.assert_array_equal(getattr(windows.transitions, name)[start],
                                          getattr(stored, name)[slots], err_msg=name)
        last = stored.last[slots]
        np.testing.assert_array_equal(windows.continues[start], [not last[0], not last[1],
                                                                 False])
    # A termination discounts by 0, a truncation by gamma (it bootstraps).
    terminated = rows["terminated"][:5].reshape(-1)
    np.testing.assert_allclose(windows.transitions.discount[:, 0],
                               np.where(terminated, 0.0, GAMMA))


@pytest.mark.edge
def test_shard_puts_each_actor_priority_on_the_window_its_row_completes():
    # n = 3, 2 envs: a window reaches 4 slots on. Window 1 (rows 0-2 -> slots 0-5): only
    # row 2 completes windows (those starting at slots 0, 1). Window 2 (rows 3-5, slots
    # 6-11) completes the windows at slots 2-7; a NaN takes the largest priority so far.
    shard = _shard()
    actor = FakeActor(0, 5)
    incarnation = shard.register(0)
    rows, meta = actor.window(incarnation)
    rows["priority"] = np.array([[np.nan, np.nan], [np.nan, np.nan], [0.5, 2.0]], np.float32)
    assert shard.add(rows, meta)["accepted"]
    leaves = np.asarray(shard.buffers[0].tree.levels[-1])
    np.testing.assert_allclose(leaves[:6], [0.5, 2.0, 0, 0, 0, 0])
    rows, meta = actor.window(incarnation)
    rows["priority"] = np.array([[0.25, np.nan], [3.0, 0.125], [1.5, 0.75]], np.float32)
    shard.add(rows, meta)
    leaves = np.asarray(shard.buffers[0].tree.levels[-1])
    # NaN: the maximum so far, 2.0 (before this window's 3.0 raised it)
    np.testing.assert_allclose(leaves[:12], [0.5, 2.0, 0.25, 2.0, 3.0, 0.125, 1.5, 0.75,
                                             0, 0, 0, 0])
    assert float(shard.buffers[0].max_priority) == 3.0
    assert shard.priority_total() == pytest.approx(leaves.sum())
    assert shard.stats()["priority_total"] == pytest.approx(leaves.sum())


@pytest.mark.edge
def test_shard_draws_actors_and_windows_in_proportion_to_priority():
    # Actor 0's windows at slots 0, 1 have priorities 1 and 3; actor 1's at slots 0, 1
    # have 2 and 2 (total 4 each, so each buffer is drawn half the time). Over many draws
    # each (actor, slot) comes up with probability priority / 8, and a draw carries the
    # priority, the source buffer and the buffer's count at the draw.
    shard = _shard(n_step=1)
    for actor_id, priorities in ((0, [1.0, 3.0]), (1, [2.0, 2.0])):
        actor = FakeActor(actor_id, 7, window_steps=1)
        rows, meta = actor.window(shard.register(actor_id))
        rows["priority"] = np.array([priorities], np.float32)
        shard.add(rows, meta)
    batches, stats = shard.sample(50, jax.random.PRNGKey(0))  # 50 x 64 draws
    source, index = batches["source"].reshape(-1), batches["window"].indices.reshape(-1)
    counts = np.array([[np.mean((source == a) & (index == i)) for i in (0, 1)] for a in (0, 1)])
    np.testing.assert_allclose(counts, [[1 / 8, 3 / 8], [2 / 8, 2 / 8]], atol=0.03)
    expected = np.where(source == 0, np.where(index == 0, 1.0, 3.0), 2.0)
    np.testing.assert_array_equal(batches["priority"].reshape(-1), expected)
    assert np.all(batches["drawn_at"] == NUM_ENVS) and stats["priority_total"] == 8.0
    # The actors' observations say which actor wrote them.
    np.testing.assert_array_equal(batches["window"].transitions.obs[..., 0, 0].reshape(-1),
                                  source)


@pytest.mark.edge
def test_late_priority_updates_skip_the_slots_rewritten_since_their_draw():
    # Capacity 8; drawn after 6 writes; 4 more writes rewrite slots 6, 7, 0, 1. Updates
    # for slots 0, 1, 2, 5, 7 then change only 2 and 5; index -1 is not this buffer's.
    agent = _agent(n_step=1)
    replay = host_replay.UniformReplay(agent, 1)
    buffer = replay.init(np.zeros(4, np.float32), 8, 1)
    actor = FakeActor(0, 1, window_steps=6)

    def add(steps):
        actor.window_steps = steps
        rows, _ = actor.window(0)
        return replay.add_window(buffer, {k: v[:, :1] for k, v in rows.items()}, GAMMA)

    buffer = add(6)
    drawn_at = int(buffer.num_added)
    buffer = add(4)
    before = np.asarray(buffer.tree.levels[-1]).copy()
    indices = np.array([0, 1, 2, 5, 7, -1])
    buffer = prioritized.update_unless_rewritten(
        buffer, indices, np.full(6, drawn_at), np.array([9.0, 9.0, 0.5, 0.25, 9.0, 9.0]))
    after = np.asarray(buffer.tree.levels[-1])
    expected = before.copy()
    expected[[2, 5]] = [0.5, 0.25]
    np.testing.assert_array_equal(after, expected)
    assert float(buffer.tree.total()) == pytest.approx(expected.sum())
    assert float(buffer.max_priority) == 1.0  # the dropped 9s raise nothing


@pytest.mark.unit
def test_learner_weights_use_the_probability_over_all_shards():
    # Two shards with priority totals 6 and 2 (sum 8), 10 transitions in all; a batch
    # holds windows of priorities 4, 1, 2: P = 1/2, 1/8, 1/4, so with beta = 1
    # w = 1/(10 P) over the largest = [1/5, 4/5, 2/5] / (4/5) = [1/4, 1, 1/2].
    weights = apex_sampling.global_importance_weights(
        np.array([[4.0, 1.0, 2.0]]), np.array([6.0, 2.0]), np.array([4.0, 6.0]), 1.0)
    np.testing.assert_allclose(np.asarray(weights), [[0.25, 1.0, 0.5]], rtol=1e-6)
    half = apex_sampling.global_importance_weights(
        np.array([[4.0, 1.0, 2.0]]), np.array([6.0, 2.0]), np.array([4.0, 6.0]), 0.5)
    np.testing.assert_allclose(np.asarray(half), [[0.5, 1.0, 0.5 ** 0.5]], rtol=1e-6)
