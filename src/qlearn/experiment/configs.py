"""Configuration resolution, once per command: options (and a preset) -> validated,
frozen (agent config, ``TrainConfig``); and back from a run folder's config.json."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from qlearn import presets
from qlearn.agents.algorithms import ALGORITHMS, algorithm_of, config_class, is_config
from qlearn.agents.configs import DQNConfig
from qlearn.envs import sources
from qlearn.errors import ConfigError, RunFolderError, require
from qlearn.loops import select
from qlearn.loops.train_config import TrainConfig


def _plain(value):
    """NumPy scalars (and tuples of them) as Python numbers, so that every field takes
    them alike (``errors.is_int``) and config.json can hold them."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple):
        return tuple(_plain(v) for v in value)
    return value


def make_configs(config=None, *, given_env=None, **options) -> tuple[Any, TrainConfig]:
    """Resolve and validate both configs (agent: any algorithm's config, or its name;
    default DQNConfig); unknown option names are a ConfigError.

    ``options`` may name any TrainConfig field and any field of the agent config (the
    latter replace those of ``config``). With ``preset=NAME`` (``qlearn.presets``) the
    preset's values are the base and the given options override them; a preset cannot be
    combined with a ``config`` object. Under both lie the run settings of the
    algorithm's row (``Algorithm.train_defaults``). The loop is recorded resolved
    ("auto" becomes "jax_native" or "host"), so config.json says which loop ran.
    ``given_env``: the env object a Python caller gave (``resolve_run``), checked in place
    of the ``env`` string.
    """
    algo = None
    if isinstance(config, str):  # an algorithm's name: its default config
        algo, config = config, None
        config_class(algo)  # a one-line ConfigError for an unknown name
    if config is not None and not is_config(config):
        raise ConfigError("config", type(config).__name__, "must be an agent config ("
                          + ", ".join(row.config_class.__name__ for row in ALGORITHMS.values())
                          + f"), an algorithm name ({', '.join(ALGORITHMS)}) or None")
    options = {name: _plain(value) for name, value in options.items()}
    preset = options.pop("preset", None) or ""
    if preset not in ("", "none"):
        if config is not None:
            raise ConfigError("preset", preset, "cannot be combined with a config object; "
                              "pass agent options as keyword arguments instead")
        preset_algo = presets.algo_of(preset)
        if algo is not None and algo != preset_algo:
            raise ConfigError("preset", preset, f"is a preset of {preset_algo}, not {algo}; "
                              f"allowed with {algo}: " + (", ".join(
                                  presets.of_algo(algo)) or "none"))
        algo = preset_algo
    agent_cls = (config_class(algo) if algo is not None else
                 DQNConfig if config is None else type(config))
    agent_names = {f.name for f in dataclasses.fields(agent_cls)}
    train_names = {f.name for f in dataclasses.fields(TrainConfig)}
    for name in options:
        if name not in agent_names | train_names:
            raise ConfigError(name, options[name], f"unknown option; allowed: "
                              f"{', '.join(sorted(agent_names | train_names))}")
    agent_options = {k: v for k, v in options.items() if k in agent_names and v is not None}
    train_options = {k: v for k, v in options.items() if k in train_names and v is not None}
    agent_options, train_options = presets.resolve(preset, agent_options, train_options)
    train_options = {**algorithm_of(agent_cls()).train_defaults, **train_options}
    if isinstance(agent_options.get("hidden_sizes"), list):
        agent_options["hidden_sizes"] = tuple(agent_options["hidden_sizes"])
    config = dataclasses.replace(agent_cls() if config is None else config, **agent_options)
    config = dataclasses.replace(config, **{f.name: _plain(getattr(config, f.name))
                                            for f in dataclasses.fields(config)})
    train_config = TrainConfig(**train_options)
    select.validate(config, train_config, given_env)
    return config, dataclasses.replace(train_config, loop=select.loop_name(train_config))


def configs_from_dict(data: dict, run_dir: Path, env=None) -> tuple[Any, TrainConfig]:
    """Rebuild and validate the configs of a run folder's config.json (the dataset of an
    offline run is needed to resume it, not to load or evaluate it). ``env``: the object
    a run trained on when config.json could not name it (``given:...``), given again."""
    try:
        cls = config_class(data.get("algo"))
    except ConfigError:
        raise RunFolderError(f"{run_dir}: algo {data.get('algo')!r} is not supported here") \
            from None
    try:
        agent_fields = dict(data["agent"])
        agent_fields["hidden_sizes"] = tuple(agent_fields["hidden_sizes"])
        agent_config = cls(**agent_fields)
        train_config = TrainConfig(**data["train"])
    except (TypeError, KeyError) as e:
        raise RunFolderError(f"{run_dir}/config.json: does not match this qlearn version "
                             f"({e})") from None
    if sources.is_given(train_config.env) and env is None:
        raise RunFolderError(f"{run_dir}: it trained on an env object given in Python "
                             f"({train_config.env.removeprefix(sources.GIVEN)}); pass it "
                             f"again (env=...)")
    select.validate(agent_config, dataclasses.replace(train_config, offline=""), env)
    return agent_config, train_config


def comparable(config: dict | None) -> dict | None:
    """A config as JSON would give it back, without the library version (any version may
    resume a checkpoint of the same format), an agent field added since it was written
    filled in with its default (which is how the older version ran)."""
    if config is None:
        return None
    data = {k: v for k, v in json.loads(json.dumps(config)).items() if k != "qlearn_version"}
    if isinstance(data.get("agent"), dict):
        data["agent"] = {**_agent_defaults(data.get("algo")), **data["agent"]}
    return data


def _agent_defaults(algo) -> dict:
    """The algorithm's config fields that have defaults, as JSON gives them back ({} for
    a name this version does not know)."""
    try:
        cls = config_class(algo)
    except ConfigError:
        return {}
    return json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(cls)
                                  if f.default is not dataclasses.MISSING}))


@dataclasses.dataclass(frozen=True)
class RunConfigs:
    """What one training request resolves to: the agent's config, the run's, and the
    distribution's (an ``ApexConfig``, or None for one process); ``env``, the env object
    a Python caller gave that config.json cannot name (``qlearn.envs.sources``), or None."""
    agent: Any
    train: TrainConfig
    apex: Any = None
    env: Any = None


def resolve_run(config=None, *, distributed: str = "", **options) -> RunConfigs:
    """The one door of ``qlearn train`` and ``qlearn.train``: (algorithm or config, env,
    preset, options) -> validated configs, so that the same request gives the same
    config.json from either.

    Beyond ``make_configs``: an env with a preset of its own for the algorithm
    (``presets.for_env``: Acrobot-v1, MinAtar and Atari ids, ...) takes it when no
    ``preset`` is given and the agent config is not given as an object; this is announced
    once, as an INFO record of the "qlearn" logger (the CLI prints it on stderr).
    ``preset="none"`` keeps the plain defaults. An offline run without an env takes its
    dataset's. ``distributed="apex"`` takes the ``ApexConfig`` fields from ``options``
    (they are refused without it), trains on the host loop (its actors step Gymnasium
    envs) and takes no env preset.
    """
    from qlearn.distributed.apex_config import ApexConfig

    apex_names = {f.name for f in dataclasses.fields(ApexConfig)}
    apex_options = {k: options.pop(k) for k in list(options)
                    if k in apex_names and options[k] is not None}
    if distributed not in ("", "apex"):
        raise ConfigError("distributed", distributed, "allowed: apex (or none)")
    if apex_options and not distributed:
        name = sorted(apex_options)[0]
        raise ConfigError(name, apex_options[name], "needs --distributed apex")
    if options.get("offline") and options.get("env") is None:
        from qlearn.replay import dataset

        options["env"] = dataset.load(options["offline"])[1].get("env")
    if options.get("env") is None:
        options["env"] = TrainConfig.env
    given = _given_env(options)
    if distributed:
        loop = options.get("loop") or "auto"
        if loop not in ("auto", "host"):
            raise ConfigError("loop", loop, "must be host with distributed apex (its actors "
                              "step Gymnasium envs)")
        options["loop"] = "host"
    elif options.get("preset") is None and not options.get("offline") \
            and isinstance(options["env"], str) and (config is None or isinstance(config, str)):
        name = presets.for_env(options["env"], config or "dqn")
        if name:
            options["preset"] = name
            logging.getLogger("qlearn").info(
                "env %s takes preset %r (given options override its values; preset 'none' "
                "for the plain defaults)", options["env"], name)
    agent, train = make_configs(config, given_env=given, **options)
    apex = None
    if distributed:
        require(given is None, "env", train.env, "must be an id or an import path with "
                "distributed apex (its actors build their own envs)")
        apex = ApexConfig(**apex_options)
        apex.validate(agent, train)
    return RunConfigs(agent, train, apex, given)


def _given_env(options: dict):
    """An env given as an object: its import path in ``options["env"]`` where it has one
    (then None is returned), else its ``given:`` description, with the loop it needs and
    a vector env's count; the object is returned."""
    env = options["env"]
    if isinstance(env, str):
        return None
    path = sources.import_path(env)
    options["env"] = path or sources.describe(env)
    if path is not None:
        return None
    if (options.get("loop") or "auto") == "auto":
        options["loop"] = "jax_native" if sources.gives_gymnax(env) else "host"
    count = getattr(env, "num_envs", None)
    if isinstance(count, int):  # a gymnasium VectorEnv trains as it is
        require(options.get("num_envs") in (None, count), "num_envs",
                options.get("num_envs"), f"must be the given vector env's ({count})")
        options["num_envs"] = count
    return env
