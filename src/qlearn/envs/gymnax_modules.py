"""gymnax's modules, imported one at a time.

``import gymnax`` runs the package's ``__init__``, which imports every environment gymnax
has, among them Pong, whose module imports seaborn, scipy.stats and matplotlib: about a
second before anything trains. qlearn needs the base modules (``environment``,
``spaces``) and the one environment in use. ``load(name)`` imports the module ``name``
without running the ``__init__`` of ``gymnax`` and ``gymnax.environments``: while it
imports, those two parents are empty placeholder packages with the real search paths,
and they are taken out of ``sys.modules`` afterwards, so a later ``import gymnax`` (by
the user, or by ``gymnax_make`` for an env registered at run time) runs the real package,
which then finds the modules already loaded and reuses them: the classes stay the same
objects. When gymnax is already imported, ``load`` is a plain import.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import types

_PARENTS = ("gymnax", "gymnax.environments")

# gymnax's built-in ids -> "module:class" (as gymnax.registration maps them); ids not
# here (registered at run time) go through gymnax.make.
BUILTIN = {
    "CartPole-v1": "classic_control.cartpole:CartPole",
    "Pendulum-v1": "classic_control.pendulum:Pendulum",
    "Acrobot-v1": "classic_control.acrobot:Acrobot",
    "MountainCar-v0": "classic_control.mountain_car:MountainCar",
    "MountainCarContinuous-v0": "classic_control.continuous_mountain_car:"
                                "ContinuousMountainCar",
    "Asterix-MinAtar": "minatar.asterix:MinAsterix",
    "Breakout-MinAtar": "minatar.breakout:MinBreakout",
    "Freeway-MinAtar": "minatar.freeway:MinFreeway",
    "Seaquest-MinAtar": "minatar.seaquest:MinSeaquest",
    "SpaceInvaders-MinAtar": "minatar.space_invaders:MinSpaceInvaders",
    "Catch-bsuite": "bsuite.catch:Catch",
    "DeepSea-bsuite": "bsuite.deep_sea:DeepSea",
    "MemoryChain-bsuite": "bsuite.memory_chain:MemoryChain",
    "UmbrellaChain-bsuite": "bsuite.umbrella_chain:UmbrellaChain",
    "DiscountingChain-bsuite": "bsuite.discounting_chain:DiscountingChain",
    "MNISTBandit-bsuite": "bsuite.mnist:MNISTBandit",
    "SimpleBandit-bsuite": "bsuite.bandit:SimpleBandit",
    "FourRooms-misc": "misc.rooms:FourRooms",
    "MetaMaze-misc": "misc.meta_maze:MetaMaze",
    "PointRobot-misc": "misc.point_robot:PointRobot",
    "BernoulliBandit-misc": "misc.bernoulli_bandit:BernoulliBandit",
    "GaussianBandit-misc": "misc.gaussian_bandit:GaussianBandit",
    "Reacher-misc": "misc.reacher:Reacher",
    "Swimmer-misc": "misc.swimmer:Swimmer",
    "Pong-misc": "misc.pong:Pong",
    "FrozenLake-misc": "misc.frozen_lake:FrozenLake",
}


def load(name: str) -> types.ModuleType:
    """The module ``name`` (under ``gymnax.environments``), imported without gymnax's
    package ``__init__`` unless gymnax is imported already."""
    if "gymnax" in sys.modules:
        return importlib.import_module(name)
    spec = importlib.util.find_spec("gymnax")  # finds the package without running it
    root = list(spec.submodule_search_locations)
    placeholders = {}
    for parent in _PARENTS:
        module = types.ModuleType(parent)
        module.__path__ = root if parent == "gymnax" else [os.path.join(p, "environments")
                                                          for p in root]
        placeholders[parent] = sys.modules[parent] = module
    try:
        return importlib.import_module(name)
    finally:
        for parent, module in placeholders.items():
            if sys.modules.get(parent) is module:
                del sys.modules[parent]


def environment() -> types.ModuleType:
    """``gymnax.environments.environment`` (the Environment base class, EnvState...)."""
    return load("gymnax.environments.environment")


def spaces() -> types.ModuleType:
    """``gymnax.environments.spaces``."""
    return load("gymnax.environments.spaces")


def registered_ids() -> list[str]:
    """gymnax's built-in ids, and those registered at run time when gymnax is imported."""
    extra = sys.modules.get("gymnax.registration")
    return list(BUILTIN) + [i for i in getattr(extra, "registered_envs", ())
                            if i not in BUILTIN]


def make(env_id: str):
    """(env, default params) of a gymnax id, as ``gymnax.make(env_id)`` returns them."""
    if env_id in BUILTIN:
        module, cls = BUILTIN[env_id].split(":")
        env = getattr(load(f"gymnax.environments.{module}"), cls)()
        return env, env.default_params
    import gymnax

    return gymnax.make(env_id)
