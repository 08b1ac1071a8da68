"""What a run leaves: ``TrainResult``, the final files of a run folder, and ``load``."""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from qlearn.agents.algorithms import algo_name, algorithm
from qlearn.errors import ConfigError, CorruptFileError, QlearnWarning, RunFolderError
from qlearn.experiment import checkpoint, early_stop, plots
from qlearn.experiment.configs import comparable, configs_from_dict
from qlearn.experiment.run_folder import config_dict, read_config, read_metrics
from qlearn.loops import select
from qlearn.loops.train_config import TrainConfig

CHECKPOINTS = {"final": Path("checkpoints") / "final.msgpack",
               "best": Path("checkpoints") / "best.msgpack"}


@dataclass
class TrainResult:
    """What a training run returns.

    Attributes:
      agent_config: the resolved agent config (``DQNConfig``, ``QTOptConfig``, ...).
      train_config: the resolved ``TrainConfig``.
      metrics: one dict per evaluation per seed (the rows of metrics.csv).
      params: final online-network parameters of every seed, stacked on axis 0.
      best_params: the parameters of each seed's best greedy evaluation.
      run_dir: the run folder, or None when nothing was written.
      stopped_early: why the run ended before total_steps (``qlearn.experiment.early_stop``),
        or None when it ran to the end.
      env: the env object the run was given in Python, where config.json cannot name it
        (``qlearn.envs.sources``); else None.
    """

    agent_config: Any  # DQNConfig or QTOptConfig
    train_config: TrainConfig
    metrics: list[dict]
    params: Any
    best_params: Any
    run_dir: Path | None = None
    stopped_early: str | None = None
    env: Any = None

    def policy(self, seed: int = 0, which: str = "final", key=None) -> Callable:
        """A jitted greedy policy for one seed, in NumPy as Gymnasium's ``step`` takes it:
        one observation [*obs_shape] -> a Python int (discrete actions) or a float array
        (QT-Opt's box); a batch [batch, *obs_shape] -> an int or float array [batch, ...].

        ``which``: "final" parameters or those of the "best" evaluation. ``key``: PRNG
        key of the policy's own randomness (QT-Opt's CEM; DQN's argmax uses none),
        split at every call; default PRNGKey(seed).
        """
        key = jax.random.PRNGKey(seed) if key is None else key
        trainer = select.make_trainer(self.agent_config,
                                      dataclasses.replace(self.train_config, offline=""),
                                      self.env)
        agent, obs_ndim = trainer.agent, len(trainer.observation_shape)
        one = jax.tree_util.tree_map(lambda x: x[seed], self.chosen_params(which))
        hyperparams = trainer.hyperparams
        keys = [key]

        @jax.jit
        def greedy(obs, key):
            if obs.ndim == obs_ndim:
                return agent.greedy(one, obs[None], key, hyperparams)[0][0]
            return agent.greedy(one, obs, key, hyperparams)[0]

        def act(obs):
            keys[0], call_key = jax.random.split(keys[0])
            action = np.asarray(greedy(jnp.asarray(obs), call_key))
            return action.item() if action.ndim == 0 else action

        return act

    def save(self, path) -> "TrainResult":
        """Write this result as a run folder at ``path`` (config.json, metrics.csv, the
        final and best parameters, the learning curve), for a run trained with
        ``out=None``; ``load``, ``evaluate`` and ``plot`` read it like any other. It holds
        no checkpoint, so it cannot be resumed. Returns the result with ``run_dir`` set.

        Raises:
          ConfigError: ``path`` cannot be created; RunFolderError: it already holds a
            run or another process writes it.
        """
        from qlearn.experiment.run_folder import RunWriter, check_output_path, hold

        path = check_output_path(path)
        config = config_dict(algo_name(self.agent_config), self.agent_config,
                             self.train_config)
        with hold(path):
            if (path / "config.json").exists():
                raise RunFolderError(f"{path}: already holds a run; choose another folder")
            RunWriter(path, config, tensorboard=False, rows=self.metrics).close()
            saved = dataclasses.replace(self, run_dir=path)
            write_final(path, saved)
            if self.stopped_early:
                early_stop.write_stopped(path, int(max(r["step"] for r in self.metrics)),
                                         self.stopped_early)
        return saved

    def chosen_params(self, which: str):
        """The "final" or the "best" parameters (stacked over seeds)."""
        if which not in CHECKPOINTS:
            raise ConfigError("which", which, f"allowed: {', '.join(CHECKPOINTS)}")
        return self.params if which == "final" else self.best_params


def write_final(out: Path, result: TrainResult) -> None:
    """The end of a run folder: final and best parameters and the learning curve."""
    agent_config, train_config = result.agent_config, result.train_config
    config = config_dict(algo_name(agent_config), agent_config, train_config)
    header = {"kind": "params", "config": config}
    checkpoint.save(out / CHECKPOINTS["final"], result.params, header)
    checkpoint.save(out / CHECKPOINTS["best"], result.best_params, header)
    plots.learning_curves({train_config.env: result.metrics}, out / "learning_curve.png",
                          title=f"{algorithm(config['algo']).title} on {train_config.env}"
                          + (" (offline)" if train_config.offline else ""))


def is_finished(run_dir: Path) -> bool:
    """Whether the run folder holds a finished run (its final and best parameters)."""
    return all((Path(run_dir) / path).exists() for path in CHECKPOINTS.values())


def check_params_header(path: Path, header: dict, config: dict) -> None:
    """Refuse (RunFolderError) a parameter file written by another run: its header's
    configuration must be the run folder's config.json (the library version aside)."""
    def core(data):  # what a run's parameters depend on (config.json may hold more)
        data = comparable(data) if isinstance(data, dict) else {}
        return {k: data.get(k) for k in ("format_version", "algo", "train", "agent")}

    if header.get("kind") != "params" or core(header.get("config")) != core(config):
        raise RunFolderError(f"{path}: written by another run (its configuration differs "
                             f"from {Path(path).parent.parent / 'config.json'})")


def finished_problem(run_dir: Path) -> str | None:
    """Why a finished-looking run folder is not a sound finished run (a corrupt or
    foreign final/best file), or None when it is."""
    config = read_config(run_dir)
    for which in CHECKPOINTS:
        path = Path(run_dir) / CHECKPOINTS[which]
        try:
            check_params_header(path, checkpoint.read_header(path), config)
        except RunFolderError as error:
            return str(error)
    return None


def unfinished(run_dir: Path) -> bool:
    """Whether a run of a sweep or comparison is still to run: not finished, or its final
    files are corrupt or another run's (said in one line; it is then continued from its
    newest checkpoint)."""
    if not is_finished(run_dir):
        return True
    problem = finished_problem(run_dir)
    if problem is not None:
        warnings.warn(f"{problem}; running it again from its newest checkpoint",
                      QlearnWarning, stacklevel=2)
    return problem is not None


def _read_params(run_dir: Path, which: str, template, config: dict):
    """The ``which`` parameters of a run folder, their checksum and configuration checked."""
    path = run_dir / CHECKPOINTS[which]
    if not path.exists():
        raise RunFolderError(f"{run_dir}: the run has not finished (no {path}); "
                             f"continue it with resume")
    params, header = checkpoint.load(path, template)
    check_params_header(path, header, config)
    return params


def load_params(run_dir: str | Path, which: str = "final",
                env=None) -> tuple[Any, TrainConfig, Any]:
    """(agent config, train config, parameters stacked over seeds) of a finished run, from
    config.json and the ``which`` ("final" or "best") parameter file alone; metrics.csv is
    not read. A corrupt final.msgpack falls back to best.msgpack, said in one line (a
    QlearnWarning). ``env``: as for ``load``."""
    if which not in CHECKPOINTS:
        raise ConfigError("which", which, f"allowed: {', '.join(CHECKPOINTS)}")
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    agent_config, train_config = configs_from_dict(config, run_dir, env)
    trainer = select.make_trainer(agent_config, dataclasses.replace(train_config, offline=""),
                                  env)
    try:
        template = trainer.params_template()
    finally:
        trainer.close()
    try:
        return agent_config, train_config, _read_params(run_dir, which, template, config)
    except CorruptFileError as error:
        if which != "final":
            raise
        params = _read_params(run_dir, "best", template, config)
        warnings.warn(f"{error}; using the best parameters ({run_dir / CHECKPOINTS['best']}) "
                      f"instead", QlearnWarning, stacklevel=2)
        return agent_config, train_config, params


def load(run_dir: str | Path, env=None) -> TrainResult:
    """Reload a finished run: its configuration, metrics and final and best parameters.

    The configs are rebuilt from config.json, the metrics read from metrics.csv, and
    final.msgpack and best.msgpack read into the network's parameter structure; each
    parameter file's checksum and recorded configuration are checked against
    config.json, so a file from another run or a damaged one is refused rather than
    loaded. Nothing is trained or compiled beyond building the network's template.
    ``qlearn.load`` and ``qlearn.api.load`` are this function.

    Args:
      run_dir: a run folder written by ``train`` (or ``resume``) that finished: it holds
        config.json, metrics.csv, final.msgpack and best.msgpack.
      env: the env object the run trained on, when it was given as an object that
        config.json cannot name (a lambda, an instance; ``qlearn.envs.sources``).

    Returns:
      TrainResult: the run's agent and train configs, its metrics rows, the final
        and best parameters of every seed (stacked on axis 0) and ``run_dir``.

    Raises:
      RunFolderError: ``run_dir`` is not a run folder, its config.json is missing,
        corrupt or of another qlearn version, its metrics.csv is unreadable, or the run
        has not finished (no final parameters).
      CorruptFileError: a parameter file fails its checksum or belongs to another
        configuration (a RunFolderError too).
    """
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    agent_config, train_config = configs_from_dict(config, run_dir, env)
    trainer = select.make_trainer(agent_config, dataclasses.replace(train_config, offline=""),
                                  env)
    template = trainer.params_template()
    loaded = {which: _read_params(run_dir, which, template, config)
              for which in ("final", "best")}
    stopped = early_stop.read_stopped(run_dir)
    return TrainResult(agent_config, train_config, read_metrics(run_dir), loaded["final"],
                       loaded["best"], run_dir,
                       stopped_early=None if stopped is None else stopped["reason"], env=env)
