"""The Python API: train, evaluate, load a run and act greedily with it.

    import qlearn
    result = qlearn.train(qlearn.DQNConfig(double_q=True), env="CartPole-v1", seeds=4,
                          total_steps=50_000, out="runs/cartpole")
    act = result.policy(seed=0)          # obs -> greedy action
    returns = qlearn.evaluate("runs/cartpole", episodes=20)   # [seeds, episodes]
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import signal
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from qlearn.agents.dqn import DQNConfig
from qlearn.agents.registry import algo_name, config_class, hyperparams
from qlearn.errors import ConfigError, RunFolderError, TrainingDiverged, TrainingInterrupted
from qlearn.experiment import checkpoint, plots
from qlearn.experiment.clock import process_seconds
from qlearn.experiment.progress import ProgressBar
from qlearn.experiment.run_folder import (RunWriter, config_dict, read_config, read_metrics,
                                          rows_from_metrics, write_atomic)
from qlearn import presets
from qlearn.envs import registry
from qlearn.loops import collect as collection
from qlearn.loops import jax_native, select
from qlearn.replay import dataset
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

    agent_config: Any  # DQNConfig or QTOptConfig
    train_config: TrainConfig
    metrics: list[dict]
    params: Any
    best_params: Any
    run_dir: Path | None = None

    def policy(self, seed: int = 0, which: str = "final", key=None) -> Callable:
        """A jitted greedy policy for one seed: obs [*obs_shape] or [batch, *obs_shape] -> action(s).

        ``which``: "final" parameters or those of the "best" evaluation. ``key``: PRNG
        key of the policy's own randomness (QT-Opt's CEM; DQN's argmax uses none),
        split at every call; default PRNGKey(seed).
        """
        key = jax.random.PRNGKey(seed) if key is None else key
        return _greedy_policy(self.agent_config, self.train_config,
                              self._params(which), seed, key)

    def _params(self, which: str):
        if which not in CHECKPOINTS:
            raise ConfigError("which", which, f"allowed: {', '.join(CHECKPOINTS)}")
        return self.params if which == "final" else self.best_params


def _greedy_policy(agent_config, train_config, params, seed, key):
    if select.loop_name(train_config) == "host":
        trainer = select.make_trainer(agent_config, train_config)
        agent, obs_ndim = trainer.agent, len(trainer.observation_shape)
    else:
        env, env_params = registry.make(train_config.env, train_config.repeat_action_probability)
        agent = jax_native.build_agent(agent_config, env, env_params, train_config.env)
        obs_ndim = len(env.observation_space(env_params).shape)
    one = jax.tree_util.tree_map(lambda x: x[seed], params)
    hp = hyperparams(agent_config)
    keys = [key]

    @jax.jit
    def greedy(obs, key):
        if obs.ndim == obs_ndim:
            return agent.greedy(one, obs[None], key, hp)[0][0]
        return agent.greedy(one, obs, key, hp)[0]

    def act(obs):
        keys[0], call_key = jax.random.split(keys[0])
        return greedy(jnp.asarray(obs), call_key)

    return act


def make_configs(config=None, **options) -> tuple[Any, TrainConfig]:
    """Resolve and validate both configs (agent: DQNConfig, the default, or QTOptConfig);
    unknown option names are a ConfigError.

    ``options`` may name any TrainConfig field and any field of the agent config (the
    latter replace those of ``config``). With ``preset=NAME`` (``qlearn.presets``, DQN) the
    preset's values are the base and the given options override them; a preset cannot be
    combined with a ``config`` object.
    """
    agent_cls = DQNConfig if config is None else type(config)
    agent_names = {f.name for f in dataclasses.fields(agent_cls)}
    train_names = {f.name for f in dataclasses.fields(TrainConfig)}
    for name in options:
        if name not in agent_names | train_names:
            raise ConfigError(name, options[name], f"unknown option; allowed: "
                              f"{', '.join(sorted(agent_names | train_names))}")
    agent_options = {k: v for k, v in options.items() if k in agent_names and v is not None}
    train_options = {k: v for k, v in options.items() if k in train_names and v is not None}
    preset = train_options.pop("preset", "")
    if preset and config is not None:
        raise ConfigError("preset", preset, "cannot be combined with a config object; pass "
                          "agent options as keyword arguments instead")
    agent_options, train_options = presets.resolve(preset, agent_options, train_options)
    if isinstance(agent_options.get("hidden_sizes"), list):
        agent_options["hidden_sizes"] = tuple(agent_options["hidden_sizes"])
    config = dataclasses.replace(agent_cls() if config is None else config, **agent_options)
    train_config = TrainConfig(**train_options)
    select.validate(config, train_config)
    # Record the loop that runs it ("auto" resolved), so config.json says which.
    return config, dataclasses.replace(train_config, loop=select.loop_name(train_config))


def train(config=None, *, env: str = "CartPole-v1", seeds: int = 1,
          out: str | Path | None = None, progress: bool = False, tensorboard: bool = True,
          on_chunk: Callable[[list[dict]], None] | None = None, distributed: str = "",
          **train_options) -> TrainResult:
    """Train DQN or QT-Opt: on a JAX-native environment, one vmapped program for all
    seeds; on a Gymnasium one (``loop="host"``, or any id gymnax does not know), the host
    loop, one seed.

    With ``offline="DATA"`` (a dataset from ``collect``) the agent learns from the dataset
    only and the env is used just for the greedy evaluations.

    With a run folder, a full checkpoint is written every ``checkpoint_period`` env steps
    and at the end; SIGINT or SIGTERM stops the run after its current chunk with a
    checkpoint (``TrainingInterrupted``), and ``resume(out)`` continues it exactly.

    Args:
      config: agent options: a ``DQNConfig`` (default ``DQNConfig()``) or a
        ``QTOptConfig``; the type selects the algorithm.
      env: environment id.
      seeds: number of seeds trained at once.
      out: run folder to write (config.json, metrics.csv, tb/, checkpoints, figure); None
        writes nothing.
      progress: show a progress bar on stderr.
      tensorboard: write TensorBoard event files into the run folder.
      on_chunk: called with the new metrics rows after every evaluation.
      distributed: "" (one process) or "apex": distributed actors, a replay service and
        one learner on Ray (``qlearn.distributed.apex``; needs ``qlearn[ray]``), for
        host-loop envs; its options are the ``ApexConfig`` fields (num_actors,
        param_sync_period, apex_epsilon, apex_alpha, ..., ray_address), given here as
        keyword arguments and recorded in config.json under "distributed".
      **train_options: any other ``TrainConfig`` field (total_steps, num_envs, loop,
        preset, ...) or ``DQNConfig`` field (they replace those of ``config``).
    Returns:
      TrainResult.
    Raises:
      ConfigError: a bad option, before anything is compiled or written.
      TrainingInterrupted: SIGINT/SIGTERM arrived (a checkpoint was written first).
      TrainingDiverged: NaN or inf in the loss, Q-values or parameters.
    """
    if distributed:
        return _train_distributed(config, distributed, env, seeds, out, progress, tensorboard,
                                  on_chunk, train_options)
    agent_config, train_config = make_configs(config, env=env, num_seeds=seeds, **train_options)
    return _train(select.make_trainer(agent_config, train_config), out, progress, tensorboard,
                  on_chunk)


def _train_distributed(config, distributed, env, seeds, out, progress, tensorboard, on_chunk,
                       train_options) -> TrainResult:
    """``train`` with ``distributed="apex"``: the driver runs the learner and writes the
    run folder through ``_train``, as any host-loop run."""
    from qlearn.distributed import apex

    if distributed != "apex":
        raise ConfigError("distributed", distributed, "allowed: apex")
    names = {f.name for f in dataclasses.fields(apex.ApexConfig)}
    options = dict(train_options)
    apex_options = {k: options.pop(k) for k in list(options) if k in names}
    apex_options = {k: v for k, v in apex_options.items() if v is not None}
    if options.get("loop", "auto") not in ("auto", "host"):
        raise ConfigError("loop", options["loop"], "must be host with distributed apex "
                          "(its actors step Gymnasium envs)")
    options["loop"] = "host"
    agent_config, train_config = make_configs(config, env=env, num_seeds=seeds, **options)
    apex_config = apex.ApexConfig(**apex_options)
    trainer = apex.make_trainer(agent_config, train_config, apex_config)
    try:
        return _train(trainer, out, progress, tensorboard, on_chunk,
                      extra_config={"distributed": {"kind": "apex",
                                                    **dataclasses.asdict(apex_config)}})
    finally:
        trainer.close()


def resume(run_dir: str | Path, progress: bool = False, tensorboard: bool = True,
           on_chunk: Callable[[list[dict]], None] | None = None) -> TrainResult:
    """Continue a run from its newest full checkpoint, exactly as if never interrupted.

    The parameters, target parameters, optimiser state, replay contents, environment
    states, random keys, counters and metrics all come from the checkpoint; metrics.csv is
    rewritten to the rows the checkpoint holds (rows written after it are dropped and
    recomputed). wall_s continues from the checkpoint's value.

    Raises:
      RunFolderError: no run folder, no checkpoint, a corrupt one, or one written for
        another configuration or format.
    """
    run_dir = Path(run_dir)
    data = read_config(run_dir)
    agent_config, train_config = _configs_from_dict(data, run_dir)
    if select.loop_name(train_config) == "host":
        raise RunFolderError(f"{run_dir}: runs of the host loop cannot resume (Gymnasium "
                             f"environment states are not saved); start a new run")
    path = latest_checkpoint(run_dir)
    trainer = jax_native.Trainer(agent_config, train_config)
    runner, header = _load_runner(trainer, path, f"refusing to resume {run_dir} from it")
    return _train(trainer, run_dir, progress, tensorboard, on_chunk, runner=runner,
                  rows=header["rows"], wall_offset=header["wall_s"])


def _load_runner(trainer: jax_native.Trainer, path, refusal: str, data: bytes | None = None):
    """(runner, header) of the full checkpoint ``path`` (or its bytes ``data``), refused
    with a RunFolderError when written for another configuration than ``trainer``'s."""
    runner, header = checkpoint.load(path, _runner_template(trainer), data)
    expected = config_dict(algo_name(trainer.agent_config), trainer.agent_config,
                           trainer.train_config)
    if header.get("kind") != "run" or _comparable(header.get("config")) != _comparable(expected):
        raise RunFolderError(f"{path}: checkpoint was written for another configuration; "
                             f"{refusal}")
    return runner, header


def run_trial(agent_config, train_config, checkpoint_data: bytes | None,
              emit: Callable[[tuple], None], handle_signals: bool = True) -> TrainResult:
    """Train one configuration (all its seeds vmapped) without writing anything: what a
    run folder would get is handed to ``emit`` as events, in order, so that whoever
    called (the sweep's driver, perhaps on another machine) writes the folder.

    Events: ``("start", rows, step)`` once: the env step it starts from and the metrics
    rows already done (those of the checkpoint resumed from; metrics.csv is rewritten to
    them); ``("rows", rows)`` after every evaluation; ``("checkpoint", step, data)``
    every ``checkpoint_period`` env steps and at the end, ``data`` being the bytes of the
    file ``checkpoints/step_<N>.ckpt``.

    Args:
      agent_config, train_config: validated configs (``make_configs``).
      checkpoint_data: the bytes of a full checkpoint of this configuration to continue
        from exactly (JAX-native loop), or None to start afresh. A host-loop run
        cannot resume and always starts afresh.
      emit: called with each event.
      handle_signals: turn SIGINT/SIGTERM into a checkpoint and TrainingInterrupted (main
        thread only); off in a Ray worker, which Ray itself stops.
    Returns:
      TrainResult with ``run_dir`` None.
    """
    trainer = select.make_trainer(agent_config, train_config)
    runner, rows, wall, step = None, [], 0.0, 0
    if checkpoint_data is not None and not select.is_host(trainer):
        runner, header = _load_runner(trainer, "checkpoint", "refusing to resume from it",
                                      checkpoint_data)
        rows, wall, step = header["rows"], header["wall_s"], header["step"]
    emit(("start", list(rows), step))
    sink = None if select.is_host(trainer) else \
        (lambda step, data: emit(("checkpoint", step, data)))
    return _train(trainer, None, False, False, lambda new: emit(("rows", new)), runner=runner,
                  rows=rows, wall_offset=wall, checkpoint_sink=sink,
                  handle_signals=handle_signals)


def compare(grid: dict[str, list], config: DQNConfig | None = None, *,
            env: str = "CartPole-v1", seeds: int = 5, out: str | Path, progress: bool = False,
            **train_options) -> list[dict]:
    """Train every combination of ``grid`` x ``seeds`` and summarise them in one folder.

    Each configuration is one run (its seeds vmapped in one program) in
    ``out/runs/<name>/`` with over-estimation diagnostics on. ``out`` gets table.csv and
    table.md (IQM and 95% bootstrap interval over seeds of final return, area under the
    curve and mean over-estimation bias), return_and_q.png (Mnih et al. 2013, Figure 4 style),
    estimate_vs_truth.png and start_estimate_vs_truth.png (van Hasselt et al. 2016,
    Figure 5 style). Every configuration is validated before any is trained.

    Args:
      grid: field name (of DQNConfig or TrainConfig) -> list of values; the
        configurations are named by the fields with more than one value.
      config: the base agent options.
      env, seeds, out, progress: as in ``train``.
      **train_options: fixed TrainConfig options.
    Returns:
      the table: one dict per configuration.
    """
    import itertools

    from qlearn.experiment.compare import (figure_estimate_vs_truth, figure_return_and_q,
                                           summarise, value_label, write_table)

    config = DQNConfig() if config is None else config
    agent_names = {f.name for f in dataclasses.fields(config)}
    plans = []
    for values in itertools.product(*grid.values()):
        overrides = dict(zip(grid, values))
        agent_over = {k: v for k, v in overrides.items() if k in agent_names}
        train_over = {k: v for k, v in overrides.items() if k not in agent_names}
        label = ", ".join(f"{k}={value_label(v)}" for k, v in overrides.items()
                          if len(grid[k]) > 1) or "base"
        agent_config, train_config = make_configs(
            dataclasses.replace(config, **agent_over), env=env, num_seeds=seeds,
            **{**train_options, **train_over, "diagnose_overestimation": True})
        plans.append((label, agent_config, train_config))
    out = Path(out)
    runs = {}
    for label, agent_config, train_config in plans:
        name = "".join(c if c.isalnum() or c in "._" else "-" for c in label)
        result = _train(select.make_trainer(agent_config, train_config),
                        out / "runs" / name, progress, True, None)
        runs[label] = result.metrics
    table = summarise(runs)
    write_table(table, out)
    figure_return_and_q(runs, out / "return_and_q.png")
    figure_estimate_vs_truth(runs, out / "estimate_vs_truth.png")
    figure_estimate_vs_truth(runs, out / "start_estimate_vs_truth.png", start_state=True)
    return table


def _comparable(config: dict | None) -> dict | None:
    """A config as JSON would give it back, without the library version (any version may
    resume a checkpoint of the same format)."""
    if config is None:
        return None
    return {k: v for k, v in json.loads(json.dumps(config)).items() if k != "qlearn_version"}


def latest_checkpoint(run_dir: Path) -> Path:
    """The newest full checkpoint of a run folder."""
    found = sorted((Path(run_dir) / "checkpoints").glob("step_*.ckpt"))
    if not found:
        raise RunFolderError(f"{run_dir}: no checkpoint to resume from")
    return found[-1]


def _runner_template(trainer: jax_native.Trainer):
    """Shapes and dtypes of the vmapped runner of ``trainer``'s run (nothing computed)."""
    init = jax.vmap(trainer.init, in_axes=(0, None))
    return jax.eval_shape(init, jax_native.seed_keys(trainer.train_config),
                          hyperparams(trainer.agent_config))


class _StopRequest:
    """Turns SIGINT/SIGTERM into a request to stop after the current chunk.

    A second SIGINT raises KeyboardInterrupt at once (the last checkpoint stays intact).
    Handlers are installed only in the main thread and restored on exit.
    """

    def __init__(self):
        self.signum = None
        self._previous = {}

    def _handle(self, signum, _frame):
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False


class _NoStopRequest:
    """No signal handling: a stop is never requested."""

    signum = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _check_finite(metrics: dict, step: int, last_checkpoint) -> None:
    """Raise TrainingDiverged naming the first non-finite quantity of any seed."""
    checks = [("the loss or the parameters", ~metrics["finite"])]
    if metrics["evaluated"].any():
        checks.append(("the Q-values (avg_max_q)", ~np.isfinite(metrics["avg_max_q"])))
    for quantity, bad in checks:
        if bad.any():
            raise TrainingDiverged(step, quantity, int(np.argmax(bad)), last_checkpoint)


def _train(trainer: jax_native.Trainer, out, progress, tensorboard, on_chunk, runner=None,
           rows=None, wall_offset=0.0, checkpoint_sink=None,
           handle_signals=True, extra_config: dict | None = None) -> TrainResult:
    """The host side of a run: metrics, checkpoints, signals, progress; see ``train``.

    ``checkpoint_sink(step, data)``: also given every full checkpoint's file bytes (with
    or without a run folder). ``handle_signals``: install the SIGINT/SIGTERM handlers.
    ``extra_config``: more top-level entries for config.json (a distributed run's options).
    """
    agent_config, train_config = trainer.agent_config, trainer.train_config
    config = {**config_dict(algo_name(agent_config), agent_config, train_config),
              **(extra_config or {})}
    out = Path(out) if out is not None else None
    writer = RunWriter(out, config, tensorboard, rows) if out is not None else None
    rows = list(rows or [])
    bar = ProgressBar(train_config.total_steps) if progress else None
    stop = _StopRequest() if handle_signals else _NoStopRequest()
    saved = {"step": 0 if runner is None else int(jax.device_get(runner.step)[0]),
             "path": None}

    def record(runner, metrics):
        step = int(metrics["step"][0])
        wall = wall_offset + process_seconds()
        if metrics["evaluated"].any():
            new = rows_from_metrics(metrics, wall)
            rows.extend(new)
            if writer is not None:
                writer.append(new)
            if bar is not None:
                bar.update(step, float(np.nanmean(metrics["eval_return_mean"])))
            if on_chunk is not None:
                on_chunk(new)
        _check_finite(metrics, step, saved["path"])
        period = train_config.checkpoint_period
        due = step // period > saved["step"] // period or step >= train_config.total_steps
        if (out is not None or checkpoint_sink is not None) and (due or stop.signum is not None):
            header = {"kind": "run", "config": config, "step": step, "rows": rows,
                      "wall_s": wall}
            data = checkpoint.dumps(runner, header)
            if out is not None:
                saved["path"] = write_run_checkpoint(out, step, data,
                                                     train_config.keep_checkpoints)
            if checkpoint_sink is not None:
                checkpoint_sink(step, data)
            saved["step"] = step
        if stop.signum is not None:
            raise TrainingInterrupted(stop.signum, step, saved["path"] if out else None)

    try:
        with bar or contextlib.nullcontext(), stop:
            runner, _ = select.run(trainer, record, runner=runner)
    finally:
        if writer is not None:
            writer.close()
    params, best_params = jax.device_get((runner.agent.params, runner.best_params))
    result = TrainResult(agent_config, train_config, rows, params, best_params, out)
    if out is not None:
        write_final(out, result)
    return result


def write_final(out: Path, result: TrainResult) -> None:
    """The end of a run folder: final and best parameters and the learning curve."""
    agent_config, train_config = result.agent_config, result.train_config
    config = config_dict(algo_name(agent_config), agent_config, train_config)
    header = {"kind": "params", "config": config}
    checkpoint.save(out / CHECKPOINTS["final"], result.params, header)
    checkpoint.save(out / CHECKPOINTS["best"], result.best_params, header)
    plots.learning_curves({train_config.env: result.metrics}, out / "learning_curve.png",
                          title=f"{_TITLES[config['algo']]} on {train_config.env}"
                          + (" (offline)" if train_config.offline else ""))


def write_run_checkpoint(out: Path, step: int, data: bytes, keep: int) -> Path:
    """Write the checkpoint file bytes ``data`` as checkpoints/step_<step>.ckpt
    (atomically) and delete all but the newest ``keep``."""
    folder = Path(out) / "checkpoints"
    path = folder / f"step_{step:012d}.ckpt"
    write_atomic(path, data)
    for old in sorted(folder.glob("step_*.ckpt"))[:-keep]:
        old.unlink()
    return path


_TITLES = {"dqn": "DQN", "qt_opt": "QT-Opt"}


def _configs_from_dict(data: dict, run_dir: Path) -> tuple[Any, TrainConfig]:
    """Rebuild and validate the configs of a run folder's config.json."""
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
    # the dataset of an offline run is needed to resume it, not to load or evaluate it
    select.validate(agent_config, dataclasses.replace(train_config, offline=""))
    return agent_config, train_config


def load(run_dir: str | Path) -> TrainResult:
    """Reload a finished run: its configuration, metrics and final and best parameters."""
    run_dir = Path(run_dir)
    agent_config, train_config = _configs_from_dict(read_config(run_dir), run_dir)
    trainer = select.make_trainer(agent_config, dataclasses.replace(train_config, offline=""))
    template = _params_template(trainer)
    params, best_params = (checkpoint.load(run_dir / CHECKPOINTS[which], template)[0]
                           for which in ("final", "best"))
    return TrainResult(agent_config, train_config, read_metrics(run_dir), params, best_params,
                       run_dir)


def _params_template(trainer):
    """Shapes of the stacked parameters of every seed of ``trainer``'s run."""
    if select.is_host(trainer):
        return trainer.params_template()
    return _runner_template(trainer).agent.params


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
    train_config = dataclasses.replace(result.train_config, num_eval_episodes=episodes,
                                       offline="")
    trainer = select.make_trainer(result.agent_config, train_config)
    if select.is_host(trainer):
        return trainer.evaluate_seeds(result._params(which), seed)
    keys = jax.random.split(jax.random.PRNGKey(seed), train_config.num_seeds)
    returns = jax.jit(jax.vmap(trainer.evaluate))(result._params(which), keys)
    return np.asarray(returns)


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

    result = load(run_dir)
    if not isinstance(seed_index, int) or not 0 <= seed_index < result.train_config.num_seeds:
        raise ConfigError("seed_index", seed_index,
                          f"must be in [0, {result.train_config.num_seeds})")
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[seed_index], result._params(which))
    trainer = select.make_trainer(result.agent_config, result.train_config)
    path = Path(run_dir) / "video.mp4" if path is None else Path(path)
    if path.suffix.lower() not in video.FORMATS:
        raise ConfigError("video", str(path), f"allowed file types: {', '.join(video.FORMATS)}")
    if select.is_host(trainer):
        frames, total = recording.host_episode(trainer, params, seed)
    else:
        frames, total = recording.jax_native_episode(trainer, params, seed)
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
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= lowest):
            raise ConfigError(name, value, f"must be an integer >= {lowest}")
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
        act, behaviour = _run_behaviour(Path(policy), env, gym_env, env_params, act_key)
    arrays = collection.collect(gym_env, env_params, act, key, steps, num_envs)
    header = {"env": env, "seed": seed, "num_envs": num_envs, "behaviour_policy": behaviour}
    return dataset.save(out, arrays, header)


def _run_behaviour(run_dir: Path, env_id, env, env_params, key):
    """The exploration policy of a saved run at the end of its training, for collection."""
    if not (run_dir / "config.json").exists():
        raise ConfigError("policy", str(run_dir), "must be random or a run folder")
    result = load(run_dir)
    if result.train_config.env != env_id:
        raise ConfigError("policy", str(run_dir), f"was trained on "
                          f"{result.train_config.env}, not {env_id}")
    agent = jax_native.build_agent(result.agent_config, env, env_params, env_id)
    hp = hyperparams(result.agent_config)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), result.params)
    reset_key, init_key = jax.random.split(key)
    obs, _ = env.reset(reset_key, env_params)
    state = agent.init(init_key, obs, hp).replace(params=params)  # only params act
    step = result.train_config.total_steps
    behaviour = {"kind": "run", "run": str(run_dir), "algo": algo_name(result.agent_config),
                 "params": "final, seed 0", "exploration_step": step,
                 "epsilon": float(agent.exploration_parameter(hp, step)),
                 "description": "the run's exploration policy at the end of its training"}
    return (lambda k, o: agent.act(state, hp, k, o, step)), behaviour


@dataclass
class SweepResult:
    """What a sweep returns.

    Attributes:
      table: one dict per finished configuration (IQM and interval over seeds of the
        final return and the area under the curve, the searched values, the folder).
      runs: trial label -> its metrics rows.
      failed: trial label -> why it failed (divergence, or the backend's error).
      out: the sweep folder.
      starts: trial label -> the env step of each start of the trial in this call (0:
        from scratch; a resumed trial starts at its checkpoint's step; two or more
        entries: a failed or killed worker's trial was retried). Skipped finished
        trials are absent.
    """

    table: list[dict]
    runs: dict[str, list[dict]]
    failed: dict[str, str]
    out: Path
    starts: dict[str, list[int]] = dataclasses.field(default_factory=dict)


class _TrialFolder:
    """A trial's run folder, written by the driver from the trial's events
    (``run_trial``) and final result."""

    def __init__(self, run_dir: Path, agent_config, train_config, tensorboard: bool):
        self.run_dir = run_dir
        self.config = config_dict(algo_name(agent_config), agent_config, train_config)
        self.keep = train_config.keep_checkpoints
        self.tensorboard = tensorboard
        self.writer = None
        self.step = 0

    def apply(self, event: tuple) -> None:
        kind = event[0]
        if kind == "start":  # (again, after a retry: the rows of its checkpoint)
            self.close()
            self.writer = RunWriter(self.run_dir, self.config, self.tensorboard, event[1])
            self.step = int(event[2])
        elif kind == "rows":
            self.writer.append(event[1])
            self.step = int(event[1][-1]["step"])
        elif kind == "checkpoint":
            write_run_checkpoint(self.run_dir, event[1], event[2], self.keep)

    def finish(self, result: TrainResult) -> None:
        self.close()
        write_final(self.run_dir, dataclasses.replace(result, run_dir=self.run_dir))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _worker_setup():
    """What a Ray worker runs before a trial: the driver's JAX compilation cache folder,
    if it uses one (a path of the worker's machine; harmless where it does not exist)."""
    path = jax.config.jax_compilation_cache_dir
    return functools.partial(enable_compilation_cache, path) if path else None


def _run_local(jobs, on_event, on_done) -> None:
    """The local executor of a sweep: each trial in this process, one after another."""
    for name, agent_config, train_config, data in jobs:
        try:
            outcome = run_trial(agent_config, train_config, data,
                                lambda event, name=name: on_event(name, event))
        except TrainingDiverged as error:
            outcome = str(error)
        on_done(name, outcome)


def sweep(spec, out: str | Path, *, backend: str = "local", ray_address: str | None = None,
          num_cpus_per_trial: float | None = None, num_gpus_per_trial: float | None = None,
          max_retries: int | None = None, progress: bool = False, tensorboard: bool = True,
          _crash_once=()) -> SweepResult:
    """A grid or random search over config values x seeds, in one folder.

    Each trial is one configuration with all its seeds vmapped in one program, in its own
    run folder ``out/runs/<NNN-name>/``; ``out`` gets sweep.json, table.csv, table.md,
    learning_curves.png and return_and_q.png (``qlearn.experiment.sweep``). Every
    trial's configuration is validated before anything is trained or written. Running
    the same sweep into the same folder again skips the finished trials and resumes
    interrupted ones from their newest checkpoint.

    Args:
      spec: a spec file (YAML or JSON), or spec data (a dict), or a parsed ``Spec``.
      out: the sweep folder.
      backend: "local" (the trials one after another in this process) or "ray" (each a
        Ray task; ``pip install 'qlearn[ray]'``). Either way only this process writes.
      ray_address: a Ray cluster to use (default $RAY_ADDRESS, else a local instance).
      num_cpus_per_trial, num_gpus_per_trial, max_retries: override the spec's
        (Ray only).
      progress: show a progress bar of the env steps of all trials.
      tensorboard: write TensorBoard files into the trial folders.
    Returns:
      SweepResult.
    Raises:
      ConfigError (SpecError): a bad spec, trial configuration, backend or folder.
      TrainingInterrupted: SIGINT/SIGTERM on the local backend (checkpoint written).
    """
    from qlearn.experiment import sweep as sweeps

    if backend not in ("local", "ray"):
        raise ConfigError("backend", backend, "allowed: local, ray")
    if backend == "ray":
        from qlearn.distributed import ray_runtime, ray_sweep

        ray_sweep.require()
        ray_runtime.check_address(ray_runtime.address_or_env(ray_address))
    if isinstance(spec, dict):
        spec = sweeps.parse_spec(spec)
    elif not isinstance(spec, sweeps.Spec):
        spec = sweeps.load_spec(spec)
    for name, value in (("num_cpus_per_trial", num_cpus_per_trial),
                        ("num_gpus_per_trial", num_gpus_per_trial)):
        if value is not None and (not isinstance(value, (int, float)) or value < 0):
            raise ConfigError(name, value, "must be a number >= 0")
    if max_retries is not None and (not isinstance(max_retries, int) or max_retries < 0):
        raise ConfigError("max_retries", max_retries, "must be an integer >= 0")
    trials = sweeps.expand(spec)
    configs = {}
    for trial in trials:
        try:
            configs[trial.label] = make_configs(config_class(spec.algo)(),
                                                **sweeps.options(spec, trial))
        except ConfigError as error:
            section = "space" if error.field in trial.overrides else "base"
            field = error.field if error.field in ("env", "num_seeds") else \
                f"{section}.{error.field}"
            raise sweeps.SpecError(spec.source, field, error.value, error.allowed) from None
    out = Path(out)
    sweeps.check_folder(out, spec, trials)
    write_atomic(out / "sweep.json",
                 json.dumps(sweeps.record(spec, trials), indent=2).encode())

    runs, failed, folders, jobs, steps, starts = {}, {}, {}, [], {}, {}
    labels = {t.folder: t.label for t in trials}
    for trial in trials:
        agent_config, train_config = configs[trial.label]
        run_dir = out / "runs" / trial.folder
        steps[trial.folder] = 0
        if (run_dir / CHECKPOINTS["final"]).exists() and (run_dir / CHECKPOINTS["best"]).exists():
            runs[trial.label] = read_metrics(run_dir)
            steps[trial.folder] = train_config.total_steps
            continue
        found = sorted((run_dir / "checkpoints").glob("step_*.ckpt"))
        data = found[-1].read_bytes() if found else None
        folders[trial.folder] = _TrialFolder(run_dir, agent_config, train_config, tensorboard)
        jobs.append((trial.folder, agent_config, train_config, data))
    total = sum(configs[t.label][1].total_steps for t in trials)
    bar = ProgressBar(total, value_label="last eval") if progress and jobs else None

    def on_event(name, event):
        folders[name].apply(event)
        if event[0] == "start":
            starts.setdefault(labels[name], []).append(folders[name].step)
        if bar is not None and event[0] in ("start", "rows") and event[1]:
            steps[name] = folders[name].step
            rows = event[1]
            last = [r["eval_return_mean"] for r in rows if r["step"] == rows[-1]["step"]]
            bar.update(min(sum(steps.values()), total), float(np.nanmean(last)))

    def on_done(name, outcome):
        if isinstance(outcome, str):
            failed[labels[name]] = outcome
            folders[name].close()
            return
        folders[name].finish(outcome)
        runs[labels[name]] = outcome.metrics

    try:
        with bar or contextlib.nullcontext():
            if backend == "ray" and jobs:
                ray_sweep.run(
                    jobs, run_trial, on_event, on_done, address=ray_address,
                    num_cpus=spec.num_cpus if num_cpus_per_trial is None else num_cpus_per_trial,
                    num_gpus=spec.num_gpus if num_gpus_per_trial is None else num_gpus_per_trial,
                    max_retries=spec.max_retries if max_retries is None else max_retries,
                    crash_once=_crash_once, setup=_worker_setup())
            else:
                _run_local(jobs, on_event, on_done)
    finally:
        for folder in folders.values():
            folder.close()
    table = sweeps.write_results(out, spec, trials, runs)[0] if runs else []
    return SweepResult(table, runs, failed, out, starts)
