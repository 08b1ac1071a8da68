"""Proportional prioritised replay (qlearn.replay.prioritized): the sum tree, draws by
priority, importance weights, new transitions at max priority, n-step windows, wrap-around."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qlearn.replay import prioritized, uniform


def _example():
    return uniform.Transition(obs=jnp.zeros(2), action=jnp.int32(0), reward=jnp.float32(0),
                              discount=jnp.float32(0), next_obs=jnp.zeros(2),
                              action_prob=jnp.float32(0), last=jnp.bool_(False))


def _batch(values, last=None):
    values = jnp.asarray(values, jnp.float32)
    n = values.shape[0]
    return uniform.Transition(obs=jnp.stack([values, values], -1), action=jnp.zeros(n, jnp.int32),
                              reward=values, discount=jnp.full(n, 0.9),
                              next_obs=jnp.stack([values, values], -1),
                              action_prob=jnp.ones(n),
                              last=jnp.zeros(n, bool) if last is None else jnp.asarray(last))


def _check_sums(tree):
    for level in range(tree.depth):
        above = np.asarray(tree.levels[level], np.float64)
        below = np.asarray(tree.levels[level + 1], np.float64)
        np.testing.assert_allclose(above, below[0::2] + below[1::2], rtol=1e-5, atol=1e-6)


@pytest.mark.unit
def test_tree_find_by_hand():
    tree = prioritized.tree_set(prioritized.tree_init(4), jnp.arange(4), jnp.array([1., 2, 3, 4]))
    assert float(tree.total()) == 10.0
    mass = jnp.array([0.0, 0.99, 1.0, 2.9, 3.0, 5.99, 6.0, 9.99])
    np.testing.assert_array_equal(prioritized.tree_find(tree, mass), [0, 0, 1, 1, 2, 2, 3, 3])
    # a zero-priority leaf is never found, even for mass at (or past) the total
    tree = prioritized.tree_set(prioritized.tree_init(4), jnp.arange(4), jnp.array([1., 0, 0, 0]))
    np.testing.assert_array_equal(prioritized.tree_find(tree, jnp.array([1.0, 5.0])), [0, 0])


@pytest.mark.edge
def test_tree_invariants_after_random_updates():
    rng = np.random.default_rng(0)
    tree = prioritized.tree_init(37)  # 64 leaves, 27 of them padding
    assert tree.num_leaves == 64
    leaves = np.zeros(64)
    update = jax.jit(prioritized.tree_set)
    for _ in range(30):
        index = rng.integers(0, 37, 8)
        values = rng.uniform(0, 5, 8)
        tree = update(tree, index, values)
        for i, v in zip(index, values):  # duplicates: the tree keeps one of the values
            leaves[i] = v
        got = np.asarray(tree.leaves())
        dup_ok = np.isin(got, values) | np.isclose(got, leaves)
        assert dup_ok.all()
        leaves = got.astype(np.float64)
        _check_sums(tree)
        assert float(tree.total()) == pytest.approx(leaves.sum(), rel=1e-5)


@pytest.mark.edge
def test_sampling_frequencies_match_priorities():
    buffer = prioritized.init(_example(), 6)
    buffer = prioritized.add(buffer, _batch(np.arange(6)))
    priorities = jnp.array([1.0, 2.0, 0.5, 4.0, 0.0, 2.5])
    buffer = prioritized.update_priorities(buffer, jnp.arange(6), priorities)
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    draw = jax.jit(jax.vmap(lambda k: prioritized.sample_indices(buffer, k, 50, 1.0)[0]))
    counts = np.bincount(np.asarray(draw(keys)).ravel(), minlength=6)
    expected = np.asarray(priorities) / float(priorities.sum()) * counts.sum()
    assert counts[4] == 0
    seen = expected > 0
    chi_square = np.sum((counts[seen] - expected[seen]) ** 2 / expected[seen])
    assert chi_square < 15.1  # the 0.99 quantile with 5 degrees of freedom


@pytest.mark.unit
def test_importance_weights_by_hand():
    # (N P)^-beta / max: N = 2, P = (0.2, 0.8), beta = 0.5 -> (0.4^-0.5, 1.6^-0.5) / 0.4^-0.5
    weights = prioritized.importance_weights(jnp.array([0.2, 0.8]), 2.0, 0.5)
    np.testing.assert_allclose(weights, [1.0, 0.5], rtol=1e-6)
    np.testing.assert_allclose(prioritized.importance_weights(jnp.array([0.2, 0.8]), 2.0, 0.0),
                               [1.0, 1.0])
    np.testing.assert_allclose(prioritized.priority(jnp.array([-4.0, 0.0]), 0.5),
                               [2.0 + 1e-6, 1e-6], rtol=1e-6)


@pytest.mark.edge
def test_sampled_weights_follow_the_stored_priorities():
    buffer = prioritized.add(prioritized.init(_example(), 2), _batch([0.0, 1.0]))
    buffer = prioritized.update_priorities(buffer, jnp.array([0, 1]), jnp.array([1.0, 3.0]))
    index, weights = prioritized.sample_indices(buffer, jax.random.PRNGKey(0), 64, 1.0)
    # P = (1/4, 3/4): w = (2 P)^-1 normalised -> slot 0: 1, slot 1: 1/3
    np.testing.assert_allclose(weights, np.where(np.asarray(index) == 0, 1.0, 1 / 3), rtol=1e-5)


@pytest.mark.edge
def test_new_transitions_enter_at_max_priority_with_wrap_around():
    buffer = prioritized.init(_example(), 4)
    for value in range(6):  # wraps: slots 0, 1 are overwritten by 4, 5
        buffer = prioritized.add(buffer, _batch([value]))
    np.testing.assert_array_equal(buffer.replay.storage.reward, [4, 5, 2, 3])
    np.testing.assert_array_equal(buffer.tree.leaves(), [1, 1, 1, 1])
    buffer = prioritized.update_priorities(buffer, jnp.array([1, 3]), jnp.array([5.0, 0.5]))
    assert float(buffer.max_priority) == 5.0
    buffer = prioritized.add(buffer, _batch([6]))  # slot 2 at the new max
    np.testing.assert_array_equal(buffer.tree.leaves(), [1, 5, 5, 0.5])
    _check_sums(buffer.tree)


@pytest.mark.edge
def test_n_step_windows_get_a_priority_once_written_whole():
    # n = 3, one env (stride 1): reach 2; capacity 5
    buffer = prioritized.init(_example(), 5, reach=2)
    add = jax.jit(prioritized.add)
    leaves = []
    for value in range(7):
        buffer = add(buffer, _batch([value]))
        leaves.append(np.asarray(buffer.tree.leaves())[:5].tolist())
    assert leaves[2] == [1, 0, 0, 0, 0]
    assert leaves[4] == [1, 1, 1, 0, 0]
    # counts 5 and 6 overwrite slots 0 and 1 (now the newest: 0); counts 3, 4 are whole
    assert leaves[6] == [0, 0, 1, 1, 1]
    window = prioritized.sample_windows(buffer, jax.random.PRNGKey(0), 64, 3, 1, 0.5)
    starts = np.asarray(window.indices)
    assert set(starts) <= {2, 3, 4}
    # the window from slot 4 reads counts 4, 5, 6 (slots 4, 0, 1), all written
    rewards = np.asarray(window.transitions.reward)
    np.testing.assert_array_equal(rewards[starts == 4][0], [4, 5, 6])
    np.testing.assert_array_equal(np.asarray(window.continues)[:, :2], True)


@pytest.mark.edge
def test_masked_add_prioritises_valid_rows_only():
    from qlearn.loops.host_replay import add_masked

    buffer = prioritized.init(_example(), 4)
    buffer = prioritized.add_masked(buffer, _batch([7, 8, 9]), jnp.array([True, False, True]),
                                    add_masked)
    np.testing.assert_array_equal(buffer.replay.storage.reward[:2], [7, 9])
    np.testing.assert_array_equal(buffer.tree.leaves(), [1, 1, 0, 0])
    assert int(buffer.num_added) == 2


@pytest.mark.edge
def test_empty_tree_falls_back_to_uniform_draws_with_unit_weights():
    buffer = prioritized.add(prioritized.init(_example(), 8, reach=4), _batch([1.0, 2.0]))
    assert float(buffer.tree.total()) == 0.0
    index, weights = prioritized.sample_indices(buffer, jax.random.PRNGKey(0), 32, 0.4)
    assert set(np.asarray(index)) <= {0, 1}
    np.testing.assert_array_equal(weights, 1.0)


@pytest.mark.edge
def test_frame_replay_priorities_follow_sampleable_slots():
    from qlearn.replay import prioritized_frames

    buffer = prioritized_frames.init((2, 2), 8, 1)
    one = lambda x, dtype=jnp.float32: jnp.asarray([x], dtype)
    for t, (first, end) in enumerate([(True, False), (False, False), (False, True),
                                      (True, False)]):
        frame = jnp.full((1, 2, 2), t, jnp.uint8)
        buffer = prioritized_frames.add(
            buffer, frame, one(first, bool), one(0, jnp.int32), one(float(t)), one(0.9),
            one(1.0), one(end, bool), one(end, bool), frame + 100, one(True, bool))
    # slots: 0, 1 (next written), 2 (episode end: next is the extra slot 3), 3 extra, 4 newest
    np.testing.assert_array_equal(buffer.tree.leaves()[:8], [1, 1, 1, 0, 0, 0, 0, 0])
    transitions, continues, index, weights = prioritized_frames.sample(
        buffer, jax.random.PRNGKey(0), 64, 2, 1, 1.0)
    assert set(np.asarray(index)) == {0, 1, 2}
    np.testing.assert_array_equal(transitions["reward"][:, 0], index)
    np.testing.assert_array_equal(weights, 1.0)  # equal priorities
    at_end = np.asarray(index) == 2
    np.testing.assert_array_equal(transitions["next_obs"][at_end][0, 0, -1], 102)
    buffer = prioritized.update_priorities(buffer, jnp.array([1]), jnp.array([8.0]))
    _, _, index, weights = prioritized_frames.sample(buffer, jax.random.PRNGKey(1), 64, 2, 1,
                                                     1.0)
    # P = (0.1, 0.8, 0.1): weights (3 P)^-1 / max -> 1 for slots 0 and 2, 1/8 for slot 1
    np.testing.assert_allclose(weights, np.where(np.asarray(index) == 1, 0.125, 1.0), rtol=1e-5)


@pytest.mark.edge
@pytest.mark.slow
def test_host_frame_replay_learns_with_priorities_across_wraparound():
    import qlearn
    from qlearn.loops import host
    from test_frame_replay import _factory

    agent = qlearn.DQNConfig(hidden_sizes=(8,), buffer_size=40, batch_size=4, learning_starts=20,
                             train_period=2, gamma=0.9, n_step=2, prioritized_replay=True)
    train = qlearn.TrainConfig(env="Pattern", loop="host", num_envs=2, total_steps=120,
                               eval_period=120, num_eval_episodes=1, num_heldout_states=4)
    trainer = host.make_trainer(agent, train, env=_factory, replay="frames")
    try:
        state, history = trainer.run()
    finally:
        trainer.close()
    assert bool(history[-1]["finite"][0])
    buffer = state.buffer
    store = buffer.frames
    slots = store.num_slots
    leaves = np.asarray(buffer.tree.leaves())[: 2 * slots].reshape(2, slots)
    starts = np.asarray(store.starts)
    newest = (np.asarray(store.position) - 1) % slots
    for env in range(2):
        for slot in np.flatnonzero(leaves[env] > 0):
            assert starts[env, slot] and slot != newest[env]  # a transition, next written
    assert len(np.unique(leaves[leaves > 0])) > 1  # updated after learning
