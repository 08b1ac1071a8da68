"""Which loop runs a configuration.

``TrainConfig.loop``: "jax_native" (``qlearn.loops.jax_native``), "host"
(``qlearn.loops.host``), or "auto": jax_native where gymnax or qlearn knows the id,
else host (any Gymnasium id, e.g. ``ALE/Breakout-v5`` or ``LunarLander-v3``). Every
loop is a ``qlearn.loops.interfaces.Trainer``.
"""

from __future__ import annotations

from qlearn.envs import registry, sources
from qlearn.loops import jax_native
from qlearn.loops.train_config import LOOPS


def loop_name(train_config) -> str:
    """"jax_native" or "host" for this configuration."""
    if train_config.loop != "auto":
        return train_config.loop
    env = train_config.env
    if isinstance(env, str) and (env in registry.known_ids() or sources.builds_gymnax(env)):
        return "jax_native"
    return "host"


_VALIDATED: dict = {}  # reprs of the config pairs that passed, newest last


def validate(agent_config, train_config, env=None) -> None:
    """Check both configs for the loop that will run them; raises ConfigError.

    ``env``: the object a run was given in Python (``qlearn.envs.sources``), checked in
    place of ``train_config.env``. A pair that passed is remembered by its repr (which
    tells 1 from 1.0 and True), so a command that resolves its configs once and then
    trains them builds the env once for the checks.
    """
    if env is not None:
        _check(agent_config, train_config, env)
        return
    pair = (repr(agent_config), repr(train_config))
    if pair not in _VALIDATED:
        _check(agent_config, train_config)
        _VALIDATED[pair] = None
        while len(_VALIDATED) > 64:
            del _VALIDATED[next(iter(_VALIDATED))]


def _check(agent_config, train_config, env=None) -> None:
    if train_config.loop in LOOPS and loop_name(train_config) == "host":
        from qlearn.loops import host

        host.validate(agent_config, train_config,
                      None if env is None else sources.host_env(env)[0])
    else:
        jax_native.validate(agent_config, train_config,
                            *((None, None) if env is None else sources.gymnax_pair(env)))


def make_trainer(agent_config, train_config, env=None):
    """The loop's trainer, built once (configs validated by ``validate``); ``env`` as
    there."""
    if loop_name(train_config) == "host":
        from qlearn.loops import host

        factory, vector = (None, None) if env is None else sources.host_env(env)
        return host.HostTrainer(agent_config, train_config, factory, train_envs=vector)
    return jax_native.JaxNativeTrainer(
        agent_config, train_config, *((None, None) if env is None else sources.gymnax_pair(env)))
