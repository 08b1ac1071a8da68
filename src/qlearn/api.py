"""The Python API: train, resume, evaluate, load a run and act greedily with it.

    import qlearn
    result = qlearn.train(qlearn.DQNConfig(double_q=True), env="CartPole-v1", seeds=4,
                          total_steps=50_000, out="runs/cartpole")
    act = result.policy(seed=0)          # obs -> greedy action
    returns = qlearn.evaluate("runs/cartpole", episodes=20)   # [seeds, episodes]

A thin facade. Where things happen: configs are resolved once
(``qlearn.experiment.configs.make_configs``); a loop (``qlearn.loops.select``:
``jax_native``, ``host``, or Ape-X's ``qlearn.distributed.apex``) is built once and run by
the driver (``qlearn.experiment.driver.drive``), which owns signals, checkpoints, metrics
sinks, progress and resume; ``compare`` and ``sweep`` live in ``qlearn.experiment``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp

from qlearn.agents.registry import algo_name, build_agent, traced_hyperparams
from qlearn.errors import ConfigError, is_int, require
from qlearn.experiment.compare import run_compare as compare
from qlearn.experiment.compile_cache import enable_compilation_cache
from qlearn.experiment.configs import RunConfigs, make_configs, resolve_run
from qlearn.experiment.driver import claim, drive, resume, run_trial
from qlearn.experiment import trackers
from qlearn.experiment.early_stop import StopRule
from qlearn.experiment.results import CHECKPOINTS, TrainResult, load, load_params
from qlearn.experiment.run_folder import check_output_path, folder_config
from qlearn.experiment.sweep_run import SweepResult, run_sweep as sweep
from qlearn.envs import registry, spaces
from qlearn.loops import collect as collection
from qlearn.loops import select
from qlearn.loops.train_config import TrainConfig
from qlearn.replay import dataset

__all__ = ["CHECKPOINTS", "SweepResult", "TrainConfig", "TrainResult", "collect", "compare",
           "enable_compilation_cache", "evaluate", "load", "make_configs", "record_video",
           "resolve_run", "resume", "run_trial", "sweep", "train"]


def train(config=None, *, env: str | None = None, seeds: int = 1,
          out: str | Path | None = None, progress: bool = False, tensorboard: bool = True,
          on_chunk: Callable[[list[dict]], bool | None] | None = None, distributed: str = "",
          train_config: TrainConfig | None = None, stop_at_return: float | None = None,
          stop_patience: int = 1, track=None, **train_options) -> TrainResult:
    """Train any algorithm (``qlearn algos``: DQN, QR-DQN, IQN, PQN, QT-Opt): on a
    JAX-native environment, one vmapped program for all seeds; on a Gymnasium one
    (``loop="host"``, or any id gymnax does not know), the host loop, one seed.

    With ``offline="DATA"`` (a dataset from ``collect``) the agent learns from the dataset
    only and the env is used just for the greedy evaluations.

    With a run folder, a full checkpoint is written every ``checkpoint_period`` env steps
    and at the end; SIGINT or SIGTERM stops the run after its current chunk with a
    checkpoint (``TrainingInterrupted``), and ``resume(out)`` continues it exactly.

    Args:
      config: the agent's config (``DQNConfig``, the default; ``QRDQNConfig``,
        ``IQNConfig``, ``PQNConfig``, ``QTOptConfig``: the type selects the algorithm) or
        an algorithm's name ("iqn": its default config; with ``preset=`` the preset's),
        or the ``RunConfigs`` of ``resolve_run`` (then no other option is given).
      env: environment id (default CartPole-v1; an offline run's default is its
        dataset's). Without ``preset`` and a config object, an env with a preset of its
        own takes it, with an INFO record of the "qlearn" logger (``resolve_run``, the
        same resolution as ``qlearn train``'s).
      seeds: number of seeds trained at once.
      out: run folder to write (config.json, metrics.csv, tb/, checkpoints, figure); None
        writes nothing.
      progress: show a progress bar on stderr.
      tensorboard: write TensorBoard event files into the run folder.
      track: trackers beside TensorBoard and the CSV files: "wandb" (Weights & Biases,
        ``qlearn[wandb]``), "mlflow" (``qlearn[mlflow]``), a ``module:Class`` path or
        any object with ``qlearn.experiment.trackers.Tracker``'s methods, or a list of
        them. Each is given the resolved config, every chunk's loss, mean |TD error|,
        epsilon, step size and throughput, and every evaluation's metrics.
      on_chunk: called with the new metrics rows after every evaluation; returning False
        or raising ``qlearn.StopTraining`` ends the run early, cleanly (a checkpoint and
        the final files, the reason in RUN/stopped.json and ``stopped_early``).
      distributed: "" (one process) or "apex": distributed actors, a replay service and
        one learner on Ray (``qlearn.distributed.apex``; needs ``qlearn[ray]``), for
        host-loop envs; its options are the ``ApexConfig`` fields (num_actors,
        param_sync_period, apex_epsilon, apex_alpha, ..., ray_address), given here as
        keyword arguments and recorded in config.json under "distributed".
      train_config: an already resolved ``TrainConfig`` (with ``config``, from
        ``make_configs``); then ``env``, ``seeds`` and other options are not resolved
        again and must not be given.
      stop_at_return: end the run once ``stop_patience`` evaluations in a row average at
        least this greedy return (mean over seeds); recorded in config.json, so a resumed
        run keeps the rule. None (the default) runs to total_steps.
      stop_patience: consecutive evaluations ``stop_at_return`` needs (>= 1).
      **train_options: any other ``TrainConfig`` field (total_steps, num_envs, loop,
        preset, ...) or agent config field (they replace those of ``config``).
    Returns:
      TrainResult.
    Raises:
      ConfigError: a bad option, before anything is compiled or written.
      TrainingInterrupted: SIGINT/SIGTERM arrived (a checkpoint was written first).
      TrainingDiverged: NaN or inf in the loss, Q-values or parameters.
    """
    stop_rule = None if stop_at_return is None else StopRule(stop_at_return, stop_patience)
    if stop_rule is not None:
        stop_rule.validate()
    track = trackers.resolve(track)  # a bad name is refused before anything is written
    if isinstance(config, RunConfigs) or train_config is not None:
        if train_options or distributed or config is None or (
                train_config is not None and isinstance(config, RunConfigs)):
            raise ConfigError("train_config", "given", "needs its agent config and no other "
                              "options (they were resolved with it)")
        run = config if train_config is None else RunConfigs(config, train_config)
        select.validate(run.agent, run.train)
    else:
        run = resolve_run(config, distributed=distributed, env=env, num_seeds=seeds,
                          **train_options)
    config, train_config, apex_config = run.agent, run.train, run.apex
    if apex_config is None:
        # a folder holding another run is refused before anything is built
        with claim(out, folder_config(config, train_config, stop_rule=stop_rule)):
            return drive(select.make_trainer(config, train_config, run.env), out, progress,
                         tensorboard, on_chunk, stop_rule=stop_rule, env=run.env,
                         track=track)
    from qlearn.distributed import apex

    extra = {"distributed": {"kind": "apex", **dataclasses.asdict(apex_config)}}
    with claim(out, folder_config(config, train_config, extra, stop_rule)):
        trainer = apex.make_trainer(config, train_config, apex_config)
        try:
            return drive(trainer, out, progress, tensorboard, on_chunk, extra_config=extra,
                         stop_rule=stop_rule, track=track)
        finally:
            trainer.close()


def evaluate(run_dir: str | Path, episodes: int = 10, seed: int = 1,
             which: str = "final", env=None):
    """Greedy returns of a saved run's parameters (read from config.json and the
    parameter file alone: a missing or corrupt metrics.csv does not matter; a corrupt
    final.msgpack falls back to best.msgpack with a one-line QlearnWarning).

    Each trained seed's policy acts greedily for ``episodes`` episodes on the run's own
    environment (rebuilt from config.json), without exploration and without learning.

    Args:
      run_dir: a run folder written by ``train``.
      episodes: episodes per trained seed (an integer >= 1).
      seed: evaluation seed (distinct from training's).
      which: "final" parameters or those of the "best" evaluation during training.
      env: the env object a run was given in Python that config.json cannot name (a
        lambda, an instance); a run named by id or import path needs none.

    Returns:
      numpy array [num_seeds, episodes] of undiscounted returns.

    Raises:
      ConfigError: ``episodes`` is not an integer >= 1, or ``which`` is neither "final"
        nor "best".
      RunFolderError: not a finished run folder, an unreadable config.json, or a
        parameter file that is missing or fails its checksum (a corrupt final.msgpack
        falls back to best.msgpack instead, with a QlearnWarning).
    """
    require(is_int(episodes) and episodes >= 1, "episodes", episodes, "must be an integer >= 1")
    agent_config, train_config, params = load_params(run_dir, which, env)
    train_config = dataclasses.replace(train_config, num_eval_episodes=episodes, offline="")
    trainer = select.make_trainer(agent_config, train_config, env)
    try:
        return trainer.evaluate_params(params, seed)
    finally:
        trainer.close()


def record_video(run_dir: str | Path, path: str | Path | None = None, seed: int = 1,
                 which: str = "final", seed_index: int = 0, fps: int = 30):
    """Write a video of one greedy episode of a saved run (MP4 or GIF by the suffix).

    Host-loop runs render the Gymnasium env (Atari: the emulator screen, with the run's
    eval_epsilon); JAX-native runs with grid observations (MinAtar) draw the grid.

    Args:
      run_dir: a run folder written by ``train``.
      path: output file (default RUN/video.mp4).
      seed: episode seed; which: "final" or "best" parameters; seed_index: which
        trained seed's parameters.
    Returns:
      (path written, the episode's raw return, number of frames).
    """
    from qlearn.experiment import video
    from qlearn.loops import recording

    path = video.output_path(run_dir, path)
    agent_config, train_config, params = load_params(run_dir, which)
    if not is_int(seed_index) or not 0 <= seed_index < train_config.num_seeds:
        raise ConfigError("seed_index", seed_index,
                          f"must be in [0, {train_config.num_seeds})")
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[seed_index], params)
    trainer = select.make_trainer(agent_config, dataclasses.replace(train_config, offline=""))
    frames, total = recording.episode(trainer, params, seed)
    video.write(frames, path, fps=fps)
    return path, total, len(frames)


def collect(env: str, policy: str | Path = "random", steps: int = 100_000, *,
            out: str | Path, seed: int = 0, num_envs: int = 16) -> Path:
    """Write a dataset of ``steps`` transitions (``qlearn.replay.dataset`` format).

    Args:
      env: environment id.
      policy: "random" (uniform over the action space) or a run folder, whose seed-0 final
        parameters act with the exploration of the end of its training (DQN: epsilon at
        total_steps; QT-Opt: CEM action with its Gaussian noise, epsilon at total_steps).
      steps: env steps to collect, summed over the envs.
      out: the dataset file to write (.npz).
      seed: collection seed.
      num_envs: envs stepped in parallel.
    Returns:
      the path written. The header records env, seed, num_envs and the behaviour policy.
    """
    for name, value, lowest in (("steps", steps, 1), ("num_envs", num_envs, 1),
                                ("seed", seed, 0)):
        require(is_int(value) and value >= lowest, name, value,
                f"must be an integer >= {lowest}")
    out = check_output_path(out)
    if env not in registry.known_ids():
        raise ConfigError("env", env, f"unknown environment; allowed: "
                          f"{', '.join(registry.known_ids())}")
    gym_env, env_params = registry.make(env)
    key, act_key = jax.random.split(jax.random.PRNGKey(seed))
    if str(policy) == "random":
        act = collection.uniform_policy(gym_env, env_params)
        behaviour = {"kind": "random", "description": "uniform random actions over the "
                     "action space (discrete: 1/n each; box: uniform in [low, high])"}
    else:
        run_dir = Path(policy)
        if not (run_dir / "config.json").exists():
            raise ConfigError("policy", str(run_dir), "must be random or a run folder")
        result = load(run_dir)
        if result.train_config.env != env:
            raise ConfigError("policy", str(run_dir), f"was trained on "
                              f"{result.train_config.env}, not {env}")
        if result.agent_config.exploration == "ez_greedy":
            raise ConfigError("policy", str(run_dir), "explores with ez_greedy, whose "
                              "options collect cannot replay; use random or another run")
        agent = build_agent(result.agent_config, spaces.from_gymnax(gym_env, env_params), env)
        hyperparams = traced_hyperparams(result.agent_config)
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), result.params)
        step = result.train_config.total_steps
        act = collection.exploration_policy(agent, params, gym_env, env_params, act_key, step,
                                            hyperparams)
        behaviour = {"kind": "run", "run": str(run_dir),
                     "algo": algo_name(result.agent_config), "params": "final, seed 0",
                     "exploration_step": step,
                     "epsilon": float(agent.exploration_parameter(hyperparams, step)),
                     "description": "the run's exploration policy at the end of its training"}
    arrays = collection.collect(gym_env, env_params, act, key, steps, num_envs)
    header = {"env": env, "seed": seed, "num_envs": num_envs, "behaviour_policy": behaviour}
    return dataset.save(out, arrays, header)
