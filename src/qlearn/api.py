"""The Python API: train, evaluate, load a run and act greedily with it.

    import qlearn
    result = qlearn.train(qlearn.DQNConfig(double_q=True), env="CartPole-v1", seeds=4,
                          total_steps=50_000, out="runs/cartpole")
    act = result.policy(seed=0)          # obs -> greedy action
    returns = qlearn.evaluate("runs/cartpole", episodes=20)   # [seeds, episodes]
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from qlearn.agents.dqn import DQNConfig, hyperparams
from qlearn.errors import ConfigError, RunFolderError
from qlearn.experiment import checkpoint, plots
from qlearn.experiment.clock import process_seconds
from qlearn.experiment.run_folder import RunWriter, config_dict, read_config, read_metrics
from qlearn.loops import jax_native
from qlearn.loops.jax_native import TrainConfig

CHECKPOINTS = {"final": Path("checkpoints") / "final.msgpack",
               "best": Path("checkpoints") / "best.msgpack"}


def enable_compilation_cache(path: str | None = None) -> None:
    """Use JAX's persistent compilation cache so repeat runs skip compiling.

    The folder is ``path``, else $QLEARN_CACHE_DIR, else ~/.cache/qlearn/jax; set
    QLEARN_CACHE_DIR to an empty string to disable it.
    """
    path = path if path is not None else os.environ.get(
        "QLEARN_CACHE_DIR", str(Path.home() / ".cache" / "qlearn" / "jax"))
    if not path:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@dataclass
class TrainResult:
    """What a training run returns.

    Attributes:
      agent_config, train_config: the resolved configuration.
      metrics: one dict per evaluation per seed (the rows of metrics.csv).
      params: final online-network parameters of every seed, stacked on axis 0.
      best_params: the parameters of each seed's best greedy evaluation.
      run_dir: the run folder, or None when nothing was written.
    """

    agent_config: DQNConfig
    train_config: TrainConfig
    metrics: list[dict]
    params: Any
    best_params: Any
    run_dir: Path | None = None

    def policy(self, seed: int = 0, which: str = "final") -> Callable:
        """A jitted greedy policy for one seed: obs [*obs_shape] or [batch, *obs_shape] -> action(s).

        ``which``: "final" parameters or those of the "best" evaluation.
        """
        return _greedy_policy(self.agent_config, self.train_config,
                              self._params(which), seed)

    def _params(self, which: str):
        if which not in CHECKPOINTS:
            raise ConfigError("which", which, f"allowed: {', '.join(CHECKPOINTS)}")
        return self.params if which == "final" else self.best_params


def _greedy_policy(agent_config, train_config, params, seed):
    trainer = jax_native.Trainer(agent_config, train_config)
    one = jax.tree_util.tree_map(lambda x: x[seed], params)
    obs_ndim = len(trainer.env.observation_space(trainer.env_params).shape)

    @jax.jit
    def act(obs):
        obs = jnp.asarray(obs)
        if obs.ndim == obs_ndim:
            return trainer.agent.greedy_actions(one, obs[None])[0]
        return trainer.agent.greedy_actions(one, obs)

    return act


def make_configs(config: DQNConfig | None = None, **train_options) -> tuple[DQNConfig, TrainConfig]:
    """Resolve and validate both configs; unknown option names are a ConfigError."""
    config = DQNConfig() if config is None else config
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    for name in train_options:
        if name not in known:
            raise ConfigError(name, train_options[name], f"unknown option; allowed: "
                              f"{', '.join(sorted(known))}")
    train_config = TrainConfig(**{k: v for k, v in train_options.items() if v is not None})
    jax_native.validate(config, train_config)
    return config, train_config


def train(config: DQNConfig | None = None, *, env: str = "CartPole-v1", seeds: int = 1,
          out: str | Path | None = None, progress: bool = False, tensorboard: bool = True,
          on_chunk: Callable[[list[dict]], None] | None = None, **train_options) -> TrainResult:
    """Train DQN on a JAX-native environment, one vmapped program for all seeds.

    Args:
      config: agent options (defaults: ``DQNConfig()``).
      env: environment id.
      seeds: number of seeds trained at once.
      out: run folder to write (config.json, metrics.csv, tb/, checkpoint, figure); None
        writes nothing.
      progress: show a progress bar on stderr.
      tensorboard: write TensorBoard event files into the run folder.
      on_chunk: called with the new metrics rows after every evaluation.
      **train_options: any other ``TrainConfig`` field (total_steps, num_envs, ...).
    Returns:
      TrainResult.
    Raises:
      ConfigError: a bad option, before anything is compiled or written.
    """
    agent_config, train_config = make_configs(config, env=env, num_seeds=seeds, **train_options)
    trainer = jax_native.Trainer(agent_config, train_config)
    writer = None
    if out is not None:
        writer = RunWriter(Path(out), config_dict("dqn", agent_config, train_config),
                           tensorboard=tensorboard)
    rows: list[dict] = []
    bar = _ProgressBar(train_config.total_steps) if progress else None

    def record(metrics, _elapsed):
        wall = process_seconds()
        if writer is not None:
            new = writer.write_metrics(metrics, wall)
        else:
            new = [{"seed": s, "wall_s": wall, **{k: v[s].item() for k, v in metrics.items()}}
                   for s in range(len(metrics["step"]))]
        rows.extend(new)
        if bar is not None:
            bar.update(int(metrics["step"][0]), float(np.nanmean(metrics["eval_return_mean"])))
        if on_chunk is not None:
            on_chunk(new)

    try:
        if bar is not None:
            bar.start()
        runner, _ = jax_native.run(trainer, record)
    finally:
        if bar is not None:
            bar.stop()
        if writer is not None:
            writer.close()
    params, best_params = jax.device_get((runner.agent.params, runner.best_params))
    result = TrainResult(agent_config, train_config, rows, params, best_params,
                         Path(out) if out is not None else None)
    if out is not None:
        checkpoint.save(Path(out) / CHECKPOINTS["final"], params)
        checkpoint.save(Path(out) / CHECKPOINTS["best"], best_params)
        plots.learning_curves({train_config.env: rows}, Path(out) / "learning_curve.png",
                              title=f"DQN on {train_config.env}")
    return result


class _ProgressBar:
    """A Rich progress bar: env steps, steps/s since the first chunk, latest mean eval return.

    The first chunk includes compiling, so the rate is measured from its end.
    """

    def __init__(self, total_steps: int):
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn)

        self.progress = Progress(
            TextColumn("[bold]training"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[rate]} steps/s"), TextColumn("eval {task.fields[ret]}"),
            TimeElapsedColumn(), transient=False)
        self.task = self.progress.add_task("train", total=total_steps, rate="-",
                                           ret="(compiling)")
        self.first = None  # (step, time) at the end of the first chunk

    def start(self):
        self.progress.start()

    def update(self, step: int, eval_return: float):
        now = time.perf_counter()
        if self.first is None:
            self.first = (step, now)
            rate = "-"
        else:
            rate = f"{(step - self.first[0]) / max(now - self.first[1], 1e-9):,.0f}"
        self.progress.update(self.task, completed=step, rate=rate, ret=f"{eval_return:.1f}")

    def stop(self):
        self.progress.stop()


def load(run_dir: str | Path) -> TrainResult:
    """Reload a finished run: its configuration, metrics and final parameters."""
    run_dir = Path(run_dir)
    data = read_config(run_dir)
    if data.get("algo") != "dqn":
        raise RunFolderError(f"{run_dir}: algo {data.get('algo')!r} is not supported here")
    agent_fields = dict(data["agent"])
    agent_fields["hidden_sizes"] = tuple(agent_fields["hidden_sizes"])
    try:
        agent_config = DQNConfig(**agent_fields)
        train_config = TrainConfig(**data["train"])
    except TypeError as e:
        raise RunFolderError(f"{run_dir}/config.json: does not match this qlearn version ({e})") from None
    jax_native.validate(agent_config, train_config)
    trainer = jax_native.Trainer(agent_config, train_config)
    template = _params_template(trainer)
    params, best_params = (checkpoint.load(run_dir / CHECKPOINTS[which], template)
                           for which in ("final", "best"))
    return TrainResult(agent_config, train_config, read_metrics(run_dir), params, best_params,
                       run_dir)


def _params_template(trainer: jax_native.Trainer):
    """Stacked parameters of the right shapes for every seed of ``trainer``'s run."""
    hp = hyperparams(trainer.agent_config)
    obs, _ = trainer.env.reset(jax.random.PRNGKey(0), trainer.env_params)

    def one(key):
        return trainer.agent.init(key, obs, hp).params

    keys = jax_native.seed_keys(trainer.train_config)
    return jax.device_get(jax.vmap(one)(keys))


def evaluate(run_dir: str | Path, episodes: int = 10, seed: int = 1,
             which: str = "final") -> np.ndarray:
    """Greedy returns of a saved run's parameters.

    Args:
      run_dir: a run folder written by ``train``.
      episodes: episodes per trained seed.
      seed: evaluation seed (distinct from training's).
      which: "final" parameters or those of the "best" evaluation during training.
    Returns:
      [num_seeds, episodes] undiscounted returns.
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError("episodes", episodes, "must be an integer >= 1")
    result = load(run_dir)
    train_config = dataclasses.replace(result.train_config, num_eval_episodes=episodes)
    trainer = jax_native.Trainer(result.agent_config, train_config)
    keys = jax.random.split(jax.random.PRNGKey(seed), train_config.num_seeds)
    returns = jax.jit(jax.vmap(trainer.evaluate))(result._params(which), keys)
    return np.asarray(returns)
