"""Atari vector envs from ale-py's own ``AtariVectorEnv`` (C++ threads, preprocessing
built in), set up and adapted to give what ``qlearn.envs.atari.make_atari`` gives in a
Gymnasium vector env.

Configured as ``make_atari``: frame skip 4 with the max over the last two frames, 84x84
grayscale (the same palette and OpenCV's INTER_AREA resize), a stack of 4, up to 30 no-op
starts, the episode cap, sticky actions, the minimal action set, raw rewards (no clipping),
no FIRE at reset, no life-loss terminal (the host loop makes its own from
``info["lives"]``). Autoreset is same-step. ``PaddedStacks`` then makes two things as
Gymnasium's wrappers have them:

  - at an episode start the native stack is padded with zero frames; it is padded with
    the first frame instead (``FrameStackObservation(padding_type="reset")``, the stacks
    ``qlearn.replay.frames`` rebuilds), the returned observations and the final ones
    alike;
  - ``info["_final_obs"]`` marks the envs whose ``info["final_obs"]`` (the pre-reset
    observation) holds; rewards are float64.

Where the two still differ (measured by ``tests/test_atari_vector.py``; with no no-ops
and no sticky actions both give the same frames, rewards, terminations and lives):
  - the no-op count at reset is uniform in [0, noop_max - 1] here, in [1, noop_max] with
    Gymnasium's ``AtariPreprocessing``;
  - the episode cap counts the frames after the no-op start here; the ALE setting that
    Gymnasium's path uses counts the no-op frames too (at most 30 frames, 7 agent steps);
  - the same seed gives other random streams (sticky actions, no-op counts): ale-py
    seeds each emulator with the seed itself, Gymnasium's ``AtariEnv`` with a seed drawn
    from it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from qlearn.envs import atari

# ale-py's seeds are C ints (>= 0); reset seeds are taken modulo this.
_SEED_MODULUS = 2**31 - 2**16


def native_game(env_id) -> str | None:
    """The ROM name if ale-py's vector env can build ``env_id`` as ``make_atari`` does
    (an ``ALE/<Game>-v5`` id with its default game mode, difficulty and screen
    observations), else None."""
    if not atari.is_atari(env_id):
        return None
    try:
        atari.register()
        kwargs = gym.spec(env_id).kwargs
    except (ImportError, gym.error.Error):
        return None
    unsupported = {"mode", "difficulty"} & {k for k, v in kwargs.items() if v is not None}
    if kwargs.get("obs_type", "rgb") != "rgb" or unsupported:
        return None
    return kwargs.get("game")


class PaddedStacks(VectorWrapper):
    """Same-step ``AtariVectorEnv`` -> the observations and infos of Gymnasium's Atari
    wrappers in a same-step ``SyncVectorEnv`` (see the module docstring).

    Tracks each env's steps since its reset (``age``): a stack of an env of age k < stack
    size - 1 has stack - 1 - k padding frames, set to its first real frame.
    """

    def __init__(self, env: VectorEnv):
        super().__init__(env)
        self.autoreset_mode = AutoresetMode.SAME_STEP
        self.age = np.zeros(env.num_envs, np.int64)

    def reset(self, *, seed=None, options=None):
        if isinstance(seed, (int, np.integer)):
            seed = int(seed) % _SEED_MODULUS
        obs, info = self.env.reset(seed=seed, options=options)
        self.age[(options or {}).get("reset_mask", slice(None))] = 0
        return _pad_stacks(obs, self.age), info

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(
            np.asarray(actions).astype(np.int32, copy=False))
        self.age += 1
        done = terminated | truncated
        if done.any():
            info["final_obs"] = _pad_stacks(info["final_obs"], self.age)
            info["_final_obs"] = done
            self.age[done] = 0
        return (_pad_stacks(obs, self.age), reward.astype(np.float64), terminated,
                truncated, info)


def _pad_stacks(stacks: np.ndarray, age: np.ndarray) -> np.ndarray:
    """Stacks [envs, stack, ...] with the padding frames of young envs (``age`` [envs],
    steps since reset) replaced by their first real frame, in place."""
    first = stacks.shape[1] - 1 - age
    for env in np.flatnonzero(first > 0):
        stacks[env, :first[env]] = stacks[env, first[env]]
    return stacks


def make_native_vector(game: str, num_envs: int, repeat_action_probability: float = 0.0,
                       noop_max: int = atari.NOOP_MAX,
                       max_episode_frames: int = atari.MAX_EPISODE_FRAMES) -> VectorEnv:
    """``num_envs`` preprocessed games (ROM name ``game``, see ``native_game``) stepped by
    ale-py's threads; observations [num_envs, 4, 84, 84] uint8, same-step autoreset."""
    from ale_py.vector_env import AtariVectorEnv

    envs = AtariVectorEnv(
        game, num_envs, autoreset_mode=AutoresetMode.SAME_STEP,
        max_num_frames_per_episode=max_episode_frames,
        repeat_action_probability=repeat_action_probability, full_action_space=False,
        img_height=atari.SCREEN_SIZE, img_width=atari.SCREEN_SIZE, grayscale=True,
        stack_num=atari.STACK_SIZE, frameskip=atari.FRAME_SKIP, maxpool=True,
        noop_max=noop_max, episodic_life=False, life_loss_info=False,
        reward_clipping=False, use_fire_reset=False)
    return PaddedStacks(envs)
