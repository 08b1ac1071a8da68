"""Environments a user brings in code: an env class or factory named by its import path
(``package.module:name``, on the command line as in Python), or, in Python, the object
itself (an instance, a lambda, a vector env) for one run.

A run's config.json holds a string. An importable class or factory is recorded as its
import path, which rebuilds it in any process; ``module:name`` is read as a factory when
the module has an attribute ``name`` that is not a registered Gymnasium id (so
Gymnasium's own ``module:Id`` form keeps its meaning). An object without an import path
is recorded as ``given:<what it was>``: loading such a run for evaluation or resuming it
needs the object again (``env=``).

What a source builds decides the loop: a gymnax environment (an object with
``step_env`` and ``default_params``, or an ``(env, env_params)`` pair) runs on the
JAX-native loop; a ``gymnasium.Env`` or a ``gymnasium.vector.VectorEnv`` on the host loop.
"""

from __future__ import annotations

import functools
import importlib

from qlearn.errors import ConfigError

GIVEN = "given:"


def is_given(env) -> bool:
    """Whether a run's env string names an object that only its process had."""
    return isinstance(env, str) and env.startswith(GIVEN)


def import_path(obj) -> str | None:
    """``module:qualname`` of a class or function importable as that name (not from
    ``__main__``, not a lambda or a local), else None."""
    module, name = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if not isinstance(module, str) or not isinstance(name, str) or module == "__main__" \
            or "<" in name:
        return None
    try:
        found = functools.reduce(getattr, name.split("."), importlib.import_module(module))
    except (ImportError, AttributeError):
        return None
    return f"{module}:{name}" if found is obj else None


def attribute(env_id) -> object | None:
    """The attribute a ``module:name`` id names (importing ``module``), when the module
    has one and ``name`` is not a registered Gymnasium id; else None. A module that
    cannot be imported is a one-line ConfigError naming it."""
    if not isinstance(env_id, str) or is_given(env_id):
        return None
    module, sep, name = env_id.partition(":")
    if not sep or "/" in module or not name:
        return None
    loaded = import_module(env_id, module)
    import gymnasium as gym

    if name in gym.registry:
        return None
    try:
        return functools.reduce(getattr, name.split("."), loaded)
    except AttributeError:
        return None


def import_module(env_id: str, module: str):
    """The module of a ``module:...`` env id, imported; one line naming it if it cannot be."""
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ConfigError("env", env_id, f"its module {module!r} cannot be imported "
                          f"({error})") from None


def is_gymnax(obj) -> bool:
    """A gymnax environment (or qlearn's JAX-native probes), or an (env, params) pair."""
    if isinstance(obj, tuple) and len(obj) == 2:
        obj = obj[0]
    return not isinstance(obj, type) and hasattr(obj, "step_env") and \
        hasattr(obj, "default_params")


def gymnax_pair(obj):
    """(env, env_params) of a gymnax env, a pair, or a class or factory building one."""
    if callable(obj) and not is_gymnax(obj):
        obj = obj()
    if isinstance(obj, tuple) and len(obj) == 2:
        return obj
    return obj, obj.default_params


@functools.lru_cache(maxsize=64)
def builds_gymnax(env_id: str) -> bool:
    """Whether a ``module:name`` id names a gymnax env, its class or a factory of one
    (a factory is called once to see what it builds)."""
    found = attribute(env_id)
    return found is not None and gives_gymnax(found)


def gives_gymnax(obj) -> bool:
    """Whether an env object, class or factory is (or builds) a gymnax env; a factory
    function is called once to see."""
    if is_gymnax(obj) or (isinstance(obj, type) and hasattr(obj, "step_env")):
        return True
    if isinstance(obj, type) or not callable(obj) or hasattr(obj, "step"):
        return False
    try:
        return is_gymnax(obj())
    except Exception:  # noqa: BLE001  (the host loop's checks report what the call raises)
        return False


def host_env(obj):
    """(factory of one env, ready vector env or None) for the host loop: a vector env
    trains as it is (its first env function builds the evaluation envs), an instance is
    copied (``copy.deepcopy``) for every further env, a factory is called."""
    from gymnasium.vector import VectorEnv

    if isinstance(obj, VectorEnv):
        fns = getattr(obj, "env_fns", None)
        if not fns:
            raise ConfigError("env", describe(obj), "a vector env needs its env_fns (a "
                              "SyncVectorEnv or AsyncVectorEnv) to build evaluation envs")
        return fns[0], obj
    if _is_factory(obj):
        return obj, None
    import copy

    return (lambda: copy.deepcopy(obj)), None


def _is_factory(obj) -> bool:
    """A class or a callable that is not itself an env (an env instance has ``step``)."""
    return isinstance(obj, type) or (callable(obj) and not hasattr(obj, "step"))


def describe(obj) -> str:
    """The ``given:...`` string config.json records for an object without an import path."""
    if isinstance(obj, tuple) and obj:
        obj = obj[0]
    if _is_factory(obj) and hasattr(obj, "__qualname__"):
        return f"{GIVEN}{obj.__module__}.{obj.__qualname__}"
    cls = type(obj)
    return f"{GIVEN}{cls.__module__}.{cls.__qualname__} instance"
