"""Environment ids: gymnax's registered environments plus qlearn's own."""

from __future__ import annotations

import functools

from qlearn.envs import gymnax_modules, sources
from qlearn.envs.gridworld import GRIDWORLDS
from qlearn.envs.probes import PROBES
from qlearn.envs.sticky import StickyActions
from qlearn.envs.tabular_ids import COORDS as _COORDS, TABULAR_ALIASES, tabular_ids
from qlearn.envs.toy_text import TabularEnv, gymnasium_mdp
from qlearn.errors import ConfigError


# gymnax environments that need data downloads or are not single-agent Markov tasks.
_EXCLUDED = {"MNISTBandit-bsuite"}


def make_mdp(env_id: str):
    """The exact model (``qlearn.envs.toy_text.MDP``) of a tabular id (a "-coords"
    suffix is ignored: the model is the same; a Gymnasium id names qlearn's port).

    Raises:
      ConfigError: not a tabular id.
    """
    if env_id not in tabular_ids():
        raise ConfigError("env", env_id, f"not a tabular environment; allowed: "
                          f"{', '.join(tabular_ids(coords=False))}")
    base = env_id[: -len(_COORDS)] if env_id.endswith(_COORDS) else env_id
    base = TABULAR_ALIASES.get(base, base)
    if base in GRIDWORLDS:
        return _gridworld(base)
    return gymnasium_mdp(base)


@functools.lru_cache(maxsize=None)
def _gridworld(env_id: str):
    return GRIDWORLDS[env_id]()


def known_ids() -> list[str]:
    """Every id ``make`` accepts. Gymnasium's own toy-text ids are not among them: for
    training they stay Gymnasium's envs (the host loop); ``qlearn tabular`` reads them as
    the exact models of the same envs (``make_mdp``)."""
    return ([i for i in gymnax_modules.registered_ids() if i not in _EXCLUDED] + list(PROBES)
            + [i for i in tabular_ids() if i not in TABULAR_ALIASES])


def built_in(env_id: str) -> bool:
    """Whether the id's code ships with qlearn, gymnax or Gymnasium (an id registered
    with gymnax at run time does not): then the id and the packages' versions name it."""
    return env_id in gymnax_modules.BUILTIN or env_id in PROBES or env_id in tabular_ids()


def make(env_id: str, repeat_action_probability: float = 0.0):
    """Build (env, env_params) for a JAX-native environment id.

    ``repeat_action_probability`` > 0 wraps the environment in sticky actions
    (``qlearn.envs.sticky``; Machado et al. 2018).

    Raises:
      ConfigError: the id is unknown.
    """
    if env_id in PROBES:
        env = PROBES[env_id]()
        env_params = env.default_params
    elif env_id in tabular_ids():
        env = TabularEnv(make_mdp(env_id), "coords" if env_id.endswith(_COORDS) else "onehot")
        env_params = env.default_params
    elif sources.builds_gymnax(env_id):  # module:name, the user's own gymnax env
        env, env_params = sources.gymnax_pair(sources.attribute(env_id))
    elif env_id in _EXCLUDED or env_id not in gymnax_modules.registered_ids():
        raise ConfigError("env", env_id, f"unknown environment; allowed: {', '.join(known_ids())}")
    else:
        env, env_params = gymnax_modules.make(env_id)
    if repeat_action_probability > 0:
        env = StickyActions(env, repeat_action_probability)
    return env, env_params
