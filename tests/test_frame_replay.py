"""Frame replay: the memory arithmetic, and sampled stacks equal to the ones the agent
saw, across ring wrap-around and episode boundaries (terminations and truncations)."""

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.wrappers import FrameStackObservation, TimeLimit

import qlearn
from qlearn.loops import host
from qlearn.replay import frames

SLOTS_PER_ENV = 20


@pytest.mark.unit
def test_bytes_per_transition_and_the_1m_buffer_fits_in_7_5_gb():
    assert frames.bytes_per_slot((84, 84)) == 84 * 84 + 19
    buffer = frames.init((84, 84), capacity=1_000, num_envs=4)
    total = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(buffer))
    # 1000 slots of (frame + 19 bytes) plus the per-env position and size counters.
    assert total == 1_000 * frames.bytes_per_slot((84, 84)) + 2 * 4 * 4
    assert 1_000_000 * frames.bytes_per_slot((84, 84)) <= 7.5e9
    # against 56 GB for obs + next_obs stacks and 28 GB for one stack per transition
    assert 1_000_000 * 2 * 4 * 84 * 84 > 56e9 > 28e9


class PatternEnv(gym.Env):
    """3x3 uint8 frames that name their env, episode and step; random terminations (with
    ``termination_probability`` per step)."""

    metadata = {"render_modes": []}

    def __init__(self, termination_probability: float = 0.2):
        self.termination_probability = termination_probability
        self.observation_space = gym.spaces.Box(0, 255, (3, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(3)
        self.episode = -1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.tag = int(self.np_random.integers(1, 255))
        self.t, self.episode = 0, self.episode + 1
        return self._frame(), {}

    def step(self, action):
        self.t += 1
        terminated = bool(self.np_random.random() < self.termination_probability)
        return self._frame(), float(self.t), terminated, False, {}

    def _frame(self):
        frame = self.np_random.integers(0, 256, (3, 3), dtype=np.uint8)
        frame[0] = (self.t, self.episode % 256, self.tag)
        return frame


def _factory():
    return FrameStackObservation(TimeLimit(PatternEnv(), 6), 4, padding_type="reset")


def _run(replay, buffer_size, total_steps=200):
    agent = qlearn.DQNConfig(buffer_size=buffer_size, batch_size=4, learning_starts=10**6,
                             train_period=2, gamma=0.9)
    train = qlearn.TrainConfig(env="Pattern", loop="host", num_envs=2, total_steps=total_steps,
                               eval_period=total_steps, num_eval_episodes=1,
                               num_heldout_states=4)
    trainer = host.make_trainer(agent, train, env=_factory, replay=replay)
    state, _ = trainer.run()
    return trainer, state.buffer


@pytest.fixture(scope="module")
def runs():
    """The same run (same seed, so the same actions) twice: whole stacks in a uniform
    buffer large enough to keep everything (the ground truth), and frame replay with
    20-slot rings that wrap around."""
    return _run("uniform", buffer_size=400)[1], _run("frames", buffer_size=2 * SLOTS_PER_ENV)


def _key(obs, next_obs, action, reward, discount):
    return (np.asarray(obs).tobytes(), np.asarray(next_obs).tobytes(), int(action),
            float(reward), round(float(discount), 6))


@pytest.mark.edge
def test_sampled_stacks_equal_the_stacks_seen_across_wraparound_and_episode_ends(runs):
    reference, (trainer, buffer) = runs
    size = int(reference.size)
    assert size == 200
    s = jax.tree_util.tree_map(np.asarray, reference.storage)
    order = {_key(s.obs[i], s.next_obs[i], s.action[i], s.reward[i], s.discount[i]): i
             for i in range(size)}
    terminal = s.discount == 0
    truncated = (s.next_obs[:, -1, 0, 0] == 6) & ~terminal  # the time limit is 6 steps
    # Both kinds of episode end and stacks padded at episode starts happened.
    assert terminal.any() and truncated.any()
    assert (s.obs[:, 0] == s.obs[:, 1]).all(axis=(1, 2)).any()

    assert buffer.num_slots == SLOTS_PER_ENV
    assert int(buffer.size.min()) == SLOTS_PER_ENV  # the rings wrapped (100 steps per env)
    transitions, _ = jax.jit(frames.sample, static_argnums=(2, 3, 4))(
        buffer, jax.random.PRNGKey(3), 2_000, 4, 1)
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[:, 0], transitions)
    found = [order.get(_key(batch["obs"][i], batch["next_obs"][i], batch["action"][i],
                            batch["reward"][i], batch["discount"][i])) for i in range(2_000)]
    assert None not in found  # every sampled transition is one the agent really made
    # Only transitions still in the rings (at most 20 per env, the newest) are sampled...
    assert min(found) >= size - 2 * SLOTS_PER_ENV
    # ...and most of those are reachable: the newest slots, minus the 3 oldest per env,
    # the newest per env and the extra slots of episode ends.
    assert len(set(found)) >= 2 * SLOTS_PER_ENV - 2 * 4 - 2 * 6
    assert any(terminal[i] for i in found) and any(truncated[i] for i in found)


@pytest.mark.edge
def test_n_step_windows_follow_one_env_and_stop_at_episode_ends(runs):
    reference, (_, buffer) = runs
    s = jax.tree_util.tree_map(np.asarray, reference.storage)
    order = {_key(s.obs[i], s.next_obs[i], s.action[i], s.reward[i], s.discount[i]): i
             for i in range(int(reference.size))}
    transitions, continues = jax.jit(frames.sample, static_argnums=(2, 3, 4))(
        buffer, jax.random.PRNGKey(4), 500, 4, 3)
    t = jax.tree_util.tree_map(np.asarray, transitions)
    continues = np.asarray(continues)
    assert continues[:, 0].any() and (~continues[:, 0]).any() and not continues[:, -1].any()
    for i in range(500):
        k = 0
        index = order[_key(t["obs"][i, 0], t["next_obs"][i, 0], t["action"][i, 0],
                           t["reward"][i, 0], t["discount"][i, 0])]
        while continues[i, k]:
            # The next step is the same env's next transition in the reference (2 envs
            # add in lockstep, so it is 2 slots on), inside the same episode.
            assert not s.last[index]
            k += 1
            index += 2
            assert order[_key(t["obs"][i, k], t["next_obs"][i, k], t["action"][i, k],
                              t["reward"][i, k], t["discount"][i, k])] == index
        # A window stops at an episode end, at its length, or where the data ends: an
        # env's newest transition waits for its next frame (written with the next step).
        assert k == 2 or s.last[index] or index + 2 >= 200 - 2
