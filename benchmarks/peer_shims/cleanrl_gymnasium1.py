"""Run CleanRL's dqn_atari_jax.py unmodified on Gymnasium 1.x and ale-py 0.9+ (used by
benchmarks/cleanrl_atari.py only).

Three names moved since the script was written: ale-py's envs (``BreakoutNoFrameskip-v4``)
are registered only by ``gym.register_envs(ale_py)``; ``gym.wrappers.GrayScaleObservation``
is now ``GrayscaleObservation``; ``gym.wrappers.FrameStack(env, k)`` is now
``FrameStackObservation(env, k)``. This runner makes the old names point at the new ones,
then runs their file with runpy as ``__main__`` (their tyro flags on argv). Nothing else
of theirs is changed.

    python cleanrl_gymnasium1.py PEER_DIR/cleanrl/dqn_atari_jax.py --total-timesteps ...
"""

import runpy
import sys

import ale_py
import gymnasium as gym

gym.register_envs(ale_py)
gym.wrappers.GrayScaleObservation = gym.wrappers.GrayscaleObservation
gym.wrappers.FrameStack = gym.wrappers.FrameStackObservation

if __name__ == "__main__":
    path = sys.argv[1]
    sys.argv = sys.argv[1:]
    runpy.run_path(path, run_name="__main__")
