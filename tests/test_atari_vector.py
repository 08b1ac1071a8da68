"""ale-py's own vector env (``qlearn.envs.atari_vector``) against Gymnasium's Atari
wrappers (``qlearn.envs.atari.make_atari``) in a same-step ``SyncVectorEnv``, and the
parts of the host loop's contract it must keep.

With no no-op starts and no sticky actions both are deterministic given the actions, and
they give the same observations (every pixel of the 4-frame stacks, padded at episode
starts with the first frame), rewards, terminations, truncations, lives and pre-reset
final observations. Where they differ, measured here on Breakout and Pong:
  - no-op starts: ale-py draws the count uniformly in [0, noop_max - 1], Gymnasium's
    ``AtariPreprocessing`` in [1, noop_max] (so 0..29 and 1..30 frames for 30);
  - the episode cap: ale-py counts the frames after the no-op start, the ALE setting
    behind Gymnasium's path counts the no-op frames too (a 400-frame cap: truncated at
    agent step 100 natively, at 99 through Gymnasium after 5 no-op frames);
  - the random streams of one seed (no-op counts, sticky actions) are not the same.
"""

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import qlearn
from qlearn.envs import atari, atari_vector, gymnasium_vector
from qlearn.errors import ConfigError
from qlearn.loops import host

pytestmark = pytest.mark.unit

GAME = "ALE/Breakout-v5"


def _pair(env_id, num_envs, max_episode_frames=atari.MAX_EPISODE_FRAMES):
    """The native and the Gymnasium vector env, no no-ops, no sticky actions."""
    native = atari_vector.make_native_vector(atari_vector.native_game(env_id), num_envs,
                                             noop_max=0,
                                             max_episode_frames=max_episode_frames)
    wrappers = SyncVectorEnv(
        [lambda: atari.make_atari(env_id, noop_max=0,
                                  max_episode_frames=max_episode_frames)] * num_envs,
        autoreset_mode=AutoresetMode.SAME_STEP)
    return native, wrappers


def _compare(env_id, num_envs, num_steps, max_episode_frames=atari.MAX_EPISODE_FRAMES):
    """Steps both with the same random actions; asserts equality at every step and
    returns the (terminated, truncated) counts."""
    native, wrappers = _pair(env_id, num_envs, max_episode_frames)
    (obs_n, info_n), (obs_g, info_g) = native.reset(seed=7), wrappers.reset(seed=7)
    np.testing.assert_array_equal(obs_n, obs_g)
    np.testing.assert_array_equal(info_n["lives"], info_g["lives"])
    rng = np.random.default_rng(0)
    ends = np.zeros(2, int)
    for _ in range(num_steps):
        actions = rng.integers(0, native.single_action_space.n, num_envs)
        obs_n, reward_n, term_n, trunc_n, info_n = native.step(actions)
        obs_g, reward_g, term_g, trunc_g, info_g = wrappers.step(actions)
        np.testing.assert_array_equal(obs_n, obs_g)
        np.testing.assert_array_equal(reward_n, reward_g)
        np.testing.assert_array_equal(term_n, term_g)
        np.testing.assert_array_equal(trunc_n, trunc_g)
        np.testing.assert_array_equal(info_n["lives"], info_g["lives"])
        done = term_g | trunc_g
        if done.any():
            np.testing.assert_array_equal(info_n["_final_obs"], info_g["_final_obs"])
            np.testing.assert_array_equal(info_n["final_obs"][done],
                                          np.stack(info_g["final_obs"][done]))
        ends += term_g.sum(), trunc_g.sum()
    native.close()
    wrappers.close()
    return ends


def test_native_equals_gymnasium_wrappers_frame_for_frame_across_episode_ends():
    terminated, _ = _compare(GAME, num_envs=2, num_steps=450)
    assert terminated >= 2  # both envs lost all lives at least once (game over, reset)


def test_native_equals_gymnasium_wrappers_at_the_episode_cap():
    # Pong at 200 frames: every episode is truncated at agent step 50, in both.
    terminated, truncated = _compare("ALE/Pong-v5", num_envs=2, num_steps=120,
                                     max_episode_frames=200)
    assert terminated == 0 and truncated == 4


def test_final_obs_is_pre_reset_stacks_start_padded_and_lives_in_info():
    envs = gymnasium_vector.env_factory(GAME).make_vector(2)
    assert isinstance(envs, atari_vector.PaddedStacks)
    assert gymnasium_vector.autoreset_mode(envs) == AutoresetMode.SAME_STEP
    obs, info = envs.reset(seed=2**32 - 5)  # a run's seeds are uint32: taken modulo 2**31
    assert obs.shape == (2, 4, 84, 84) and obs.dtype == np.uint8
    assert (obs == obs[:, -1:]).all()  # the first frame, four times
    assert list(info["lives"]) == [5, 5]
    rng = np.random.default_rng(1)
    lost, ended = False, 0
    for _ in range(600):
        previous, lives = obs, info["lives"]
        obs, reward, terminated, truncated, info = envs.step(rng.integers(0, 4, 2))
        assert reward.dtype == np.float64
        lost |= bool((info["lives"] < lives).any())
        for env in np.flatnonzero(terminated | truncated):
            ended += 1
            final = info["final_obs"][env]
            # the pre-reset stack continues the previous one; the new one starts afresh
            np.testing.assert_array_equal(final[:3], previous[env, 1:])
            assert (obs[env] == obs[env, -1]).all()
            assert info["lives"][env] == 5
    envs.close()
    assert lost and ended >= 2


def test_backend_choice_and_fallbacks():
    native = gymnasium_vector.env_factory(GAME, 0.25).make_vector(1)
    assert isinstance(native, atari_vector.PaddedStacks)
    native.close()
    wrappers = gymnasium_vector.env_factory(GAME, atari_backend="gymnasium").make_vector(1)
    assert isinstance(wrappers, SyncVectorEnv)
    wrappers.close()
    # rendering (videos) is Gymnasium's; non-Atari ids never go native
    assert isinstance(gymnasium_vector.env_factory(GAME, render_mode="rgb_array")
                      .make_vector(1), SyncVectorEnv)
    assert atari_vector.native_game("CartPole-v1") is None
    assert atari_vector.native_game("ALE/MontezumaRevenge-v5") == "montezuma_revenge"
    with pytest.raises(ConfigError, match="atari_backend"):
        gymnasium_vector.env_factory(GAME, atari_backend="envpool")
    with pytest.raises(ConfigError, match="atari_backend"):
        qlearn.TrainConfig(env=GAME, atari_backend="envpool").validate()


def test_noop_starts_differ_natively_0_to_29_frames():
    envs = atari_vector.make_native_vector("breakout", 8)
    _, info = envs.reset(seed=0)
    envs.close()
    frames = info["episode_frame_number"]
    assert frames.min() >= 0 and frames.max() <= atari.NOOP_MAX - 1
    assert len(set(frames.tolist())) > 3


def test_host_loop_transitions_on_native_envs_keep_the_contract():
    agent = qlearn.DQNConfig(network="nature_cnn", norm="none", buffer_size=1_000, batch_size=4,
                             learning_starts=10**6, train_period=2)
    train = qlearn.TrainConfig(env=GAME, loop="host", num_envs=2, total_steps=400,
                               eval_period=400, num_eval_episodes=1, num_heldout_states=4)
    trainer = host.make_trainer(agent, train, replay="uniform")
    state = trainer.init(trainer.hyperparams)
    assert isinstance(trainer.envs, atari_vector.PaddedStacks)
    window = trainer.collect_window(state, trainer.hyperparams, 300)
    trainer.close()
    end = window["episode_end"]
    assert end.any() and window["terminated"][end].all()  # game overs
    # next_obs continues obs (the pre-reset stack at an episode end) ...
    np.testing.assert_array_equal(window["next_obs"][:, :, :3], window["obs"][:, :, 1:])
    # ... and the next step's obs is next_obs, except after an episode end (a new start)
    same = ~end[:-1]
    np.testing.assert_array_equal(window["obs"][1:][same], window["next_obs"][:-1][same])
    starts = window["obs"][1:][end[:-1]]
    assert (starts == starts[:, -1:]).all()
