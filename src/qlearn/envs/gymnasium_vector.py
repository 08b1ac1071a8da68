"""Gymnasium environments for the host loop: ids, env objects or factories -> vector envs."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv

from qlearn.envs import atari, atari_vector, sources
from qlearn.errors import ConfigError


@dataclass(frozen=True)
class AtariFactory:
    """Builds one Atari env with DQN's preprocessing (``qlearn.envs.atari.make_atari``)
    when called; ``make_vector`` builds many: ale-py's own vector env
    (``qlearn.envs.atari_vector``) with ``backend`` "native" where it can build the id,
    else Gymnasium's wrappers in a ``SyncVectorEnv``."""

    env_id: str
    repeat_action_probability: float = 0.0
    render_mode: str | None = None
    backend: str = "native"

    def __call__(self) -> gym.Env:
        return atari.make_atari(self.env_id, self.repeat_action_probability, self.render_mode)

    def make_vector(self, num_envs: int) -> VectorEnv:
        game = atari_vector.native_game(self.env_id)
        if self.backend == "native" and game and self.render_mode is None:
            return atari_vector.make_native_vector(game, num_envs,
                                                   self.repeat_action_probability)
        return _sync_vector(self, num_envs)


def env_factory(env, repeat_action_probability: float = 0.0,
                render_mode: str | None = None,
                atari_backend: str = "native") -> Callable[[], gym.Env]:
    """A zero-argument callable building one env (``make_vector`` builds many).

    Args:
      env: a Gymnasium id (``ALE/...`` ids get DQN's Atari preprocessing,
        ``qlearn.envs.atari``: an ``AtariFactory``) or a callable returning a
        ``gymnasium.Env``.
      repeat_action_probability: sticky actions; only Atari ids support it here.
      atari_backend: Atari ids' vector envs: "native" (ale-py's, where it can build
        the id) or "gymnasium" (Gymnasium's wrappers); see ``AtariFactory``.
    Raises:
      ConfigError: an id Gymnasium does not know, sticky actions on a non-Atari id, or
        an unknown ``atari_backend``.
    """
    if atari_backend not in atari.BACKENDS:
        raise ConfigError("atari_backend", atari_backend,
                          f"allowed: {', '.join(atari.BACKENDS)}")
    if callable(env) and not isinstance(env, str):
        return OneHotIfDiscrete(env)
    own = sources.attribute(env)  # module:name of the user's env class or factory
    if own is not None:
        if not callable(own):
            raise ConfigError("env", env, f"names a {type(own).__name__}, not an env class "
                              f"or a factory")
        return OneHotIfDiscrete(own if render_mode is None else
                                functools.partial(own, render_mode=render_mode))
    gym_id = import_module_of(env)
    if atari.is_atari(env):
        try:
            atari.register()
        except ImportError:
            raise ConfigError("env", env, "needs ale-py (pip install ale-py)") from None
    try:
        gym.spec(gym_id)
    except (gym.error.Error, TypeError):
        from qlearn.envs import registry

        raise ConfigError("env", env, f"unknown environment: neither a registered Gymnasium "
                          f"id nor one of {', '.join(registry.known_ids())}") from None
    if atari.is_atari(env):
        return AtariFactory(env, repeat_action_probability, render_mode, atari_backend)
    if repeat_action_probability > 0:
        raise ConfigError("repeat_action_probability", repeat_action_probability,
                          "is supported on gymnax and Atari ids only; must be 0 here")
    return OneHotIfDiscrete(functools.partial(_make, gym_id, render_mode))


@dataclass(frozen=True)
class OneHotIfDiscrete:
    """Builds the env of ``factory``; a Discrete observation space is given to the agent
    as one-hot float vectors (``gymnasium.wrappers.TransformObservation``)."""

    factory: Callable[[], gym.Env]

    def __call__(self) -> gym.Env:
        env = self.factory()
        space = getattr(env, "observation_space", None)
        if not isinstance(space, gym.spaces.Discrete):
            return env
        import numpy as np

        n, start = int(space.n), int(space.start)
        eye = np.eye(n, dtype=np.float32)
        return gym.wrappers.TransformObservation(
            env, lambda obs: eye[int(obs) - start], gym.spaces.Box(0.0, 1.0, (n,), np.float32))


# observation spaces the agents cannot take -> the Gymnasium wrapper that makes a Box
_OBSERVATION_WRAPPERS = {"Dict": "FlattenObservation", "Tuple": "FlattenObservation",
                         "MultiDiscrete": "FlattenObservation",
                         "MultiBinary": "FlattenObservation"}


def check_env(env: gym.Env, label) -> None:
    """One-line ConfigErrors, naming the env, for spaces no agent takes (and the wrapper
    that fixes them) and for ``reset``/``step`` results of the wrong shape or type: the
    env is reset and stepped once with a sampled action."""
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box):
        kind = type(obs_space).__name__
        wrapper = _OBSERVATION_WRAPPERS.get(kind)
        fix = (f"; apply gymnasium.wrappers.{wrapper}" if wrapper else
               "; wrap the env so that it observes a Box")
        raise ConfigError("env", label, f"has a {kind} observation space; qlearn takes Box "
                          f"(any shape) or Discrete (one-hot) observations{fix}")
    if not isinstance(act_space, (gym.spaces.Discrete, gym.spaces.Box)):
        raise ConfigError("env", label, f"has a {type(act_space).__name__} action space; "
                          f"qlearn takes Discrete or Box actions (a MultiDiscrete one can be "
                          f"a Discrete over its combinations, in an ActionWrapper)")
    reset = env.reset(seed=0)
    _check_result(label, "reset()", reset, 2, obs_space)
    step = env.step(act_space.sample())
    _check_result(label, "step(action)", step, 5, obs_space)


def _check_result(label, call: str, result, length: int, space) -> None:
    import numpy as np

    what = "(obs, info)" if length == 2 else "(obs, reward, terminated, truncated, info)"
    if not isinstance(result, tuple) or len(result) != length:
        raise ConfigError("env", label, f"{call} returned {_short(result)}; Gymnasium's API "
                          f"returns {what}")
    obs = np.asarray(result[0])
    if obs.shape != space.shape or not np.issubdtype(obs.dtype, np.number) and \
            obs.dtype != bool:
        raise ConfigError("env", label, f"{call} returned an observation of shape "
                          f"{obs.shape} and dtype {obs.dtype}; its observation space is "
                          f"{space}")
    if length == 5 and not np.isscalar(result[1]) and np.ndim(result[1]) != 0:
        raise ConfigError("env", label, f"{call} returned reward {_short(result[1])}; "
                          f"it must be a number")


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def import_module_of(env_id: str) -> str:
    """The Gymnasium id of ``env_id`` in ``module:Id`` form (as ``gym.make`` reads it),
    after importing ``module`` (which registers the id); other ids unchanged. A module
    that cannot be imported is a one-line ConfigError naming it."""
    if not isinstance(env_id, str):  # refused by the id check that follows
        return env_id
    module, sep, name = env_id.partition(":")
    if not sep or "/" in module:
        return env_id
    sources.import_module(env_id, module)
    return name


def _make(env_id: str, render_mode: str | None) -> gym.Env:
    """``gym.make``, with a missing optional package (Box2D, MuJoCo) as a ConfigError;
    ``render_mode`` is passed only when rendering (an env whose constructor takes no
    ``render_mode`` is built as ``gym.make(id)`` would)."""
    try:
        return gym.make(env_id, **({} if render_mode is None else
                                   {"render_mode": render_mode}))
    except gym.error.DependencyNotInstalled as error:
        extra = " (qlearn's extra: pip install 'qlearn[box2d]')" if "box2d" in str(
            error).lower() else ""
        raise ConfigError("env", env_id, f"needs a package that is not installed: "
                          f"{str(error).splitlines()[0]}{extra}") from None


def make_vector(factory: Callable[[], gym.Env], num_envs: int) -> VectorEnv:
    """``num_envs`` envs autoreset in the same step (the pre-reset observation in
    ``info["final_obs"]`` where ``info["_final_obs"]``): the factory's own vector env if
    it has one (``AtariFactory.make_vector``), else copies stepped in this process."""
    own = getattr(factory, "make_vector", None)
    return own(num_envs) if own is not None else _sync_vector(factory, num_envs)


def _sync_vector(factory: Callable[[], gym.Env], num_envs: int) -> VectorEnv:
    return SyncVectorEnv([factory for _ in range(num_envs)],
                         autoreset_mode=AutoresetMode.SAME_STEP)


def autoreset_mode(envs: VectorEnv) -> AutoresetMode:
    """The vector env's autoreset mode (Gymnasium's default is NEXT_STEP).

    The attribute is read first: Gymnasium's vector envs also write the mode into their
    sub-envs' ``metadata`` dict, which may be a class attribute shared by other vector
    envs of the same env class.
    """
    mode = getattr(envs, "autoreset_mode", None) or envs.metadata.get(
        "autoreset_mode", AutoresetMode.NEXT_STEP)
    return AutoresetMode(mode) if not isinstance(mode, AutoresetMode) else mode

