"""Action spaces as agents see them, whatever the env library (gymnax or Gymnasium)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ActionSpace:
    """An environment's action space as agents see it, whatever the env library.

    Attributes:
      kind: "discrete", "box" or "other" (a space no agent takes).
      num_actions: the number of discrete actions (discrete only).
      low: [D] lower bounds of a 1-D box (box only; non-finite where the env has none).
      high: [D] upper bounds of a 1-D box (box only; non-finite where the env has none).
      shape: the env's own action shape (a box's; () for discrete).
    """

    kind: str
    num_actions: int = 0
    low: Any = None
    high: Any = None
    shape: tuple = ()

    @classmethod
    def discrete(cls, num_actions: int) -> "ActionSpace":
        return cls("discrete", num_actions=int(num_actions))

    @classmethod
    def box(cls, low, high, shape=None) -> "ActionSpace":
        low = np.atleast_1d(np.asarray(low, np.float32))
        high = np.broadcast_to(np.asarray(high, np.float32), low.shape).copy()
        return cls("box", low=low, high=high, shape=tuple(low.shape if shape is None
                                                          else shape))


def from_gymnax(env, env_params) -> ActionSpace:
    """The action space of a gymnax env (a scalar box is a box of shape [1])."""
    from qlearn.envs.gymnax_modules import spaces as gymnax_spaces

    spaces = gymnax_spaces()
    space = env.action_space(env_params)
    if isinstance(space, spaces.Discrete):
        return ActionSpace.discrete(space.n)
    shape = tuple(space.shape) or (1,)
    return ActionSpace.box(np.broadcast_to(np.asarray(space.low, np.float32), shape),
                           np.broadcast_to(np.asarray(space.high, np.float32), shape))


def from_gymnasium(space) -> ActionSpace:
    """The action space of a Gymnasium env; any kind other than Discrete or Box is a
    box of shape () that no agent takes."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Discrete):
        return ActionSpace.discrete(space.n)
    if isinstance(space, gym.spaces.Box):
        return ActionSpace.box(space.low, space.high, shape=tuple(space.shape))
    return ActionSpace("other")
