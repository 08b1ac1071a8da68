"""Replay's n-step windows (``uniform.sample_windows``): a window follows one env, never
joins two episodes, is cut where the data ends, and length one draws every filled slot."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qlearn.replay import uniform


def _fake_episodes(num_envs, steps, lengths):
    """Transitions of num_envs envs in lockstep; env e's episodes last lengths[e] steps.

    obs = [env, episode, time in episode]; last marks each episode's final step.
    """
    batches = []
    for t in range(steps):
        obs = np.array([[e, t // lengths[e], t % lengths[e]] for e in range(num_envs)], np.float32)
        last = np.array([t % lengths[e] == lengths[e] - 1 for e in range(num_envs)])
        batches.append(uniform.Transition(
            obs=jnp.asarray(obs), action=jnp.zeros(num_envs, jnp.int32),
            reward=jnp.asarray(obs[:, 2]), discount=jnp.full(num_envs, 0.9),
            next_obs=jnp.asarray(obs), action_prob=jnp.ones(num_envs), last=jnp.asarray(last)))
    return batches


def _filled(batches, capacity):
    """A uniform buffer of ``capacity`` slots with ``batches`` added in order."""
    buf = uniform.init(jax.tree_util.tree_map(lambda x: x[0], batches[0]), capacity)
    for batch in batches:
        buf = uniform.add(buf, batch)
    return buf


@pytest.mark.parametrize("capacity", [11, 12, 40])
@pytest.mark.edge
def test_windows_follow_one_env_and_never_mix_two_episodes(capacity):
    num_envs, length = 3, 4
    batches = _fake_episodes(num_envs, steps=9, lengths=[3, 5, 100])
    buf = _filled(batches, capacity)  # 27 transitions: capacities 11 and 12 wrap around
    window = uniform.sample_windows(buf, jax.random.PRNGKey(0), 500, length, num_envs)
    obs = np.asarray(window.transitions.obs)  # [batch, length, 3]
    continues = np.asarray(window.continues)
    written = min(capacity, 27)
    assert not continues[:, -1].any()
    for b in range(obs.shape[0]):
        for k in range(length - 1):
            if continues[b, k]:
                env, episode, time = obs[b, k]
                np.testing.assert_array_equal(obs[b, k + 1], [env, episode, time + 1])
            else:  # cut only at an episode end, or where the buffer is too short to go on
                assert bool(window.transitions.last[b, k]) or written < length * num_envs
    # env 2 never ends an episode, so its windows (all full once 4 steps are stored) run on
    starts_env2 = obs[:, 0, 0] == 2
    assert starts_env2.any() and continues[starts_env2, :-1].all()
    # each window starts at a filled slot whose (length - 1) later steps exist
    newest_time = 8
    assert obs[:, 0, 2][obs[:, 0, 0] == 2].max() <= newest_time - (length - 1)


@pytest.mark.edge
def test_windows_while_the_buffer_is_short_are_cut_at_the_data_end():
    batches = _fake_episodes(2, steps=2, lengths=[100, 100])
    buf = _filled(batches, 50)
    window = uniform.sample_windows(buf, jax.random.PRNGKey(1), 200, 3, 2)
    times = np.asarray(window.transitions.obs[:, 0, 2])
    continues = np.asarray(window.continues)
    np.testing.assert_array_equal(continues[:, 0], times == 0)  # step 1 exists only from t=0
    assert not continues[:, 1:].any()
    assert set(times.tolist()) == {0.0, 1.0}


@pytest.mark.edge
def test_window_of_length_one_samples_every_filled_slot():
    batches = _fake_episodes(2, steps=3, lengths=[2, 2])
    buf = _filled(batches, 10)
    window = uniform.sample_windows(buf, jax.random.PRNGKey(2), 2000, 1, 2)
    seen = {tuple(o) for o in np.asarray(window.transitions.obs[:, 0]).tolist()}
    assert len(seen) == 6
