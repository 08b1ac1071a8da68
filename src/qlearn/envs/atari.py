"""Atari 2600 games (ale-py) with DQN's preprocessing, from Gymnasium's wrappers.

Mnih et al. (2015) and Machado et al. (2018), as ``make_atari`` builds it:
  - ``gymnasium.make(ALE id, frameskip=1, repeat_action_probability=p,
    max_num_frames_per_episode=108_000)``: the emulator at every frame, sticky actions
    with probability p (Machado et al.; 0 for the 2015 setting, 0.25 in theirs), the
    episode cap of 108k frames (30 minutes of play), a truncation.
  - ``AtariPreprocessing(noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True)``:
    up to 30 no-op actions at reset (a uniform number in [1, 30]), each agent action
    repeated for 4 frames with the reward summed and the observation the pixel-wise max
    of the last two frames (flicker), resized to 84x84 grayscale uint8.
  - ``FrameStackObservation(4, padding_type="reset")``: the last 4 frames, [4, 84, 84];
    at an episode start the stack repeats the first frame (``qlearn.replay.frames``
    rebuilds exactly these stacks).
Reward clipping to [-1, 1] and life loss as a terminal (both for learning only; the raw
game score is what evaluation and ``train_episode_return`` report) are done by the host
loop (``qlearn.loops.host``) from the raw reward and ``info["lives"]``: a life loss sets
the transition's discount to 0 without resetting the game.

The host loop's vector envs of these games are by default ale-py's own
(``qlearn.envs.atari_vector``: the same preprocessing in C++, its envs stepped by its own
threads); ``TrainConfig.atari_backend = "gymnasium"`` steps these wrappers instead.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import gymnasium as gym

FRAME_SKIP = 4
NOOP_MAX = 30
SCREEN_SIZE = 84
STACK_SIZE = 4
MAX_EPISODE_FRAMES = 108_000
# Who builds a host loop's Atari vector env: ale-py's own (``qlearn.envs.atari_vector``)
# or Gymnasium's wrappers (``make_atari``) in a sync vector env.
BACKENDS = ("native", "gymnasium")


def is_atari(env_id) -> bool:
    """True for ale-py ids (``ALE/<Game>-v5``)."""
    return isinstance(env_id, str) and env_id.startswith("ALE/")


def register() -> None:
    """Register ale-py's ids with Gymnasium (idempotent)."""
    import ale_py
    import gymnasium as gym

    gym.register_envs(ale_py)


def make_atari(env_id: str, repeat_action_probability: float = 0.0,
               render_mode: str | None = None, noop_max: int = NOOP_MAX,
               max_episode_frames: int = MAX_EPISODE_FRAMES) -> gym.Env:
    """One preprocessed Atari env (see the module docstring); observations [4, 84, 84] uint8.

    ``qlearn.envs.atari_vector`` builds the same preprocessing as one native vector env.
    """
    import gymnasium as gym
    from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

    register()
    env = gym.make(env_id, frameskip=1, repeat_action_probability=repeat_action_probability,
                   max_num_frames_per_episode=max_episode_frames, render_mode=render_mode)
    env = AtariPreprocessing(env, noop_max=noop_max, frame_skip=FRAME_SKIP,
                             screen_size=SCREEN_SIZE, grayscale_obs=True, scale_obs=False,
                             terminal_on_life_loss=False)
    return FrameStackObservation(env, STACK_SIZE, padding_type="reset")
