"""Ape-X's replay shard in-process (no Ray): each window accepted once and counted in env
steps, n-step windows that never mix actors or episodes, sources drawn in proportion to
their size, and the back-pressure bound. ``FakeActor`` makes the windows (also used by
tests/test_apex_priorities.py)."""

import numpy as np
import pytest

from qlearn.agents import dqn
from qlearn.distributed import apex_sampling, apex_workers

NUM_ENVS = 2


class FakeActor:
    """Windows of num_envs envs whose observations say (actor, env, episode, t); an env's
    episode terminates or is truncated at a random length. Rows as host's collect_window."""

    def __init__(self, actor_id, seed, window_steps=3):
        self.actor_id, self.window_steps = actor_id, window_steps
        self.rng = np.random.default_rng(seed)
        self.episode = np.arange(NUM_ENVS) * 1000
        self.t = np.zeros(NUM_ENVS)
        self.length = self.rng.integers(1, 7, NUM_ENVS)
        self.sequence = 0

    def obs(self):
        return np.stack([np.full(NUM_ENVS, self.actor_id), np.arange(NUM_ENVS),
                         self.episode, self.t], axis=1).astype(np.float32)

    def row(self):
        obs = self.obs()
        self.t = self.t + 1
        done = self.t >= self.length
        next_obs = self.obs()
        terminated = done & (self.rng.random(NUM_ENVS) < 0.5)
        row = {"obs": obs, "action": np.zeros(NUM_ENVS, np.int32),
               "reward": np.ones(NUM_ENVS, np.float32), "terminated": terminated,
               "next_obs": next_obs, "action_prob": np.ones(NUM_ENVS, np.float32),
               "last": done, "valid": np.ones(NUM_ENVS, bool),
               "first": self.t == 1, "episode_end": done}
        self.episode = np.where(done, self.episode + 1, self.episode)
        self.t = np.where(done, 0, self.t)
        self.length = np.where(done, self.rng.integers(1, 7, NUM_ENVS), self.length)
        return row

    def window(self, incarnation):
        rows = [self.row() for _ in range(self.window_steps)]
        meta = {"actor_id": self.actor_id, "incarnation": incarnation,
                "sequence": self.sequence, "finished_return_sum": 0.0, "finished_count": 0}
        self.sequence += 1
        return {k: np.stack([r[k] for r in rows]) for k in rows[0]}, meta


def _shard(capacity=48, n_step=3, batch_size=64):
    agent = dqn.DQN(dqn.DQNConfig(n_step=n_step, batch_size=batch_size, gamma=0.9), 2)
    return apex_workers.ReplayShard([0, 1], agent, NUM_ENVS, capacity, np.zeros(4, np.float32), 0.9)


@pytest.mark.edge
def test_sampled_n_step_windows_never_mix_actors_or_episodes():
    import jax

    shard = _shard()
    actors = [FakeActor(0, 1), FakeActor(1, 2)]
    incarnation = [shard.register(0), shard.register(1)]
    rng = np.random.default_rng(0)
    key = jax.random.PRNGKey(0)
    checked_continuing = 0
    for round_ in range(40):  # wraps the 48-slot buffers several times
        i = int(rng.integers(2))
        if round_ == 20:  # actor 0 restarts: a new incarnation, a fresh trajectory
            incarnation[0] = shard.register(0)
            actors[0] = FakeActor(0, 99)
        assert shard.add(*actors[i].window(incarnation[i]))["accepted"]
        key, sample_key = jax.random.split(key)
        batches, _ = shard.sample(2, sample_key)
        obs, next_obs = batches.transitions.obs, batches.transitions.next_obs
        continues, last = batches.continues, batches.transitions.last
        for k in range(obs.shape[2] - 1):
            link = continues[:, :, k]
            # A window continues only inside one actor, env and episode, one step on ...
            for column in range(3):
                np.testing.assert_array_equal(obs[:, :, k + 1, column][link],
                                              obs[:, :, k, column][link])
            np.testing.assert_array_equal(obs[:, :, k + 1, 3][link], obs[:, :, k, 3][link] + 1)
            np.testing.assert_array_equal(next_obs[:, :, k][link], obs[:, :, k + 1][link])
            # ... and never past an episode's last step.
            assert not np.any(link & last[:, :, k])
            checked_continuing += int(link.sum())
        # Every step of a window carries the actor of its first step (each actor has its
        # own sub-buffer), even where it does not continue.
        np.testing.assert_array_equal(obs[..., 0], obs[:, :, :1, 0].repeat(obs.shape[2], 2))
    assert checked_continuing > 1000
    # The restart cut actor 0's newest row: no window joins the two incarnations.
    assert shard.report()["cuts"] == 1


@pytest.mark.edge
def test_shard_accepts_each_window_once_and_counts_env_steps():
    shard = _shard()
    actor = FakeActor(0, 3, window_steps=2)
    first = shard.register(0)
    shard.register(1)
    w0, m0 = actor.window(first)
    w1, m1 = actor.window(first)
    assert shard.add(w0, m0)["accepted"] and shard.add(w1, m1)["accepted"]
    assert not shard.add(w1, m1)["accepted"]  # a retried add
    assert not shard.add(w0, m0)["accepted"]
    assert shard.stats()["accepted_steps"] == 2 * 2 * NUM_ENVS
    second = shard.register(0)  # the actor restarted
    assert second == first + 1
    stale, stale_meta = actor.window(first)
    assert not shard.add(stale, stale_meta)["accepted"]  # the old incarnation's window
    actor.sequence = 1  # the new incarnation's window 0 went missing: cut, then accept
    w, m = actor.window(second)
    assert shard.add(w, m)["accepted"]
    report = shard.report()
    assert report["rejected"] == 3 and report["cuts"] == 2  # restart + gap
    assert report["accepted_steps"] == 3 * 2 * NUM_ENVS == sum(a[3] for a in report["accepted"])
    assert shard.stop() == report["accepted_steps"]
    w, m = actor.window(second)
    reply = shard.add(w, m)
    assert reply["stop"] and not reply["accepted"]  # after the stop nothing more counts
    assert shard.report()["accepted_steps"] == 3 * 2 * NUM_ENVS


@pytest.mark.unit
def test_batch_slots_pick_sources_in_proportion_to_their_size():
    import jax

    # [S=2 sources, M=2 batches, B=4000 slots]: source s holds the value s.
    stacked = np.stack([np.zeros((2, 4000)), np.ones((2, 4000))])
    only_second = apex_sampling.choose_sources(stacked, np.array([0.0, 5.0], np.float32), jax.random.PRNGKey(0))
    assert np.all(np.asarray(only_second) == 1)
    mixed = np.asarray(apex_sampling.choose_sources(stacked, np.array([1.0, 3.0], np.float32),
                                    jax.random.PRNGKey(1)))
    assert mixed.shape == (2, 4000) and abs(mixed.mean() - 0.75) < 0.02
    single = apex_sampling.choose_sources(stacked[:1], np.array([7.0], np.float32), jax.random.PRNGKey(2))
    assert np.asarray(single).shape == (2, 4000)


@pytest.mark.edge
def test_back_pressure_bound_is_reported_to_actors():
    shard = _shard()
    actor = FakeActor(0, 4, window_steps=2)
    incarnation = shard.register(0)
    shard.stats(allowed_steps=5)
    assert shard.add(*actor.window(incarnation))["ahead"] == 4 - 5
    assert shard.add(*actor.window(incarnation))["ahead"] == 8 - 5
    shard.stats(allowed_steps=100)
    assert shard.status()["ahead"] < 0
