"""Trackers: where a run's numbers go beside its run folder's CSV files.

Every run writes RUN/metrics.csv (one row per evaluation per seed) and RUN/training.csv
(one row per chunk per seed: ``TRAINING_COLUMNS``); a tracker receives the same rows as
they are written. TensorBoard is on by default (``tensorboard=``); Weights & Biases
(``track="wandb"``, ``pip install 'qlearn[wandb]'``) and MLflow (``track="mlflow"``,
``qlearn[mlflow]``) are asked for by name, and any object with ``Tracker``'s methods (or
a ``module:Class`` path to one) can be given too. No tracker library is imported unless
its tracker is asked for.

Names are the same everywhere: an evaluation's metrics under metrics.csv's column names
(``eval_return_mean``, ``avg_max_q``, ...), a chunk's under ``train/<column>``
(``train/loss``, ``train/abs_td``, ``train/epsilon``, ``train/learning_rate``,
``train/env_steps_per_s``, ``train/updates_per_s``). TensorBoard keeps one log per seed;
W&B and MLflow, one run per qlearn run, get the mean over seeds. What a tracker needs to
find its run again (W&B's run id, MLflow's) is kept in RUN/trackers.json, so that a
resumed run goes on logging into the same one.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import secrets
import shutil
import time
from pathlib import Path

from qlearn.errors import ConfigError

# RUN/training.csv's columns: a chunk's mean loss and mean |TD error| over its gradient
# steps (NaN for a chunk without any), the exploration rate and step size at its end, its
# gradient steps (per seed), and the run's throughput over the chunk (env steps and
# gradient steps per wall-clock second, all seeds together).
TRAINING_COLUMNS = ("seed", "step", "loss", "abs_td", "epsilon", "learning_rate", "updates",
                    "env_steps_per_s", "updates_per_s", "wall_s")
STATE_FILE = "trackers.json"
# A named tracker: (the package it needs, the extra that installs it).
NAMED = {"wandb": ("wandb", "qlearn[wandb]"), "mlflow": ("mlflow", "qlearn[mlflow]")}


class Tracker:
    """The interface a tracker implements (every method may be left as it is here).

    ``start`` is called once before the first row, with the run's resolved config (what
    config.json holds), its folder (None for a run without one) and what ``start``
    returned when this run last ran (None the first time); it returns what it needs to
    find its run again (JSON data) or None. ``log_training`` gets each chunk's rows
    (``TRAINING_COLUMNS``, one per seed), ``log_evaluation`` each evaluation's (metrics.csv's
    columns); every row holds the env step it was measured at ("step"). ``name`` keys
    what ``start`` returned in RUN/trackers.json (default: the class's name).
    """

    name = ""

    def start(self, config: dict, run_dir: Path | None, previous):
        return None

    def log_training(self, rows: list[dict]) -> None:
        pass

    def log_evaluation(self, rows: list[dict]) -> None:
        pass

    def close(self) -> None:
        pass


def resolve(track) -> list[Tracker]:
    """The trackers ``track`` names: None, one entry or a sequence of "wandb", "mlflow",
    ``module:Class`` paths and tracker objects. A name that is not one, or whose library
    is not installed, is a one-line ConfigError (checked before anything is written)."""
    if track is None:
        return []
    entries = [track] if isinstance(track, (str, Tracker)) or not _is_sequence(track) \
        else list(track)
    named = [entry for entry in entries if isinstance(entry, str)]
    for entry in named:
        if named.count(entry) > 1:
            raise ConfigError("track", entry, "is given twice")
    return [_one(entry) for entry in entries]


def name_of(tracker) -> str:
    """The name a tracker's state is kept under in RUN/trackers.json."""
    return getattr(tracker, "name", None) or type(tracker).__name__


def _is_sequence(value) -> bool:
    return isinstance(value, (list, tuple))


def _one(entry) -> Tracker:
    if not isinstance(entry, str):
        if not all(callable(getattr(entry, m, None)) for m in ("log_training", "log_evaluation")):
            raise ConfigError("track", entry, "a tracker needs log_training and "
                              "log_evaluation methods (qlearn.experiment.trackers.Tracker)")
        return entry
    if entry in NAMED:
        package, extra = NAMED[entry]
        if importlib.util.find_spec(package) is None:
            raise ConfigError("track", entry, f"needs the {package} package: "
                              f"pip install '{extra}'")
        return WandbTracker() if entry == "wandb" else MLflowTracker()
    module, sep, name = entry.partition(":")
    if not sep or not module or not name:
        raise ConfigError("track", entry, f"one of {sorted(NAMED)} or a module:Class path "
                          f"to a tracker")
    try:
        made = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as error:
        raise ConfigError("track", entry, f"cannot be imported ({error})") from None
    return _one(made() if isinstance(made, type) else made)


class Fanout:
    """The trackers of one run, started together. ``previous``: what they returned when
    this run last ran (RUN/trackers.json, by tracker name); ``state`` is the new one."""

    def __init__(self, trackers: list[Tracker], config: dict, run_dir: Path | None = None,
                 previous: dict | None = None):
        self.trackers, previous = [], previous or {}
        self.state = dict(previous)
        try:
            for tracker in trackers:
                name = name_of(tracker)
                start = getattr(tracker, "start", None)
                kept = start(config, run_dir, previous.get(name)) if start else None
                self.trackers.append(tracker)
                if kept is not None:
                    self.state[name] = kept
        except BaseException:
            self.close()
            raise

    def log_training(self, rows: list[dict]) -> None:
        for tracker in self.trackers:
            tracker.log_training(rows)

    def log_evaluation(self, rows: list[dict]) -> None:
        for tracker in self.trackers:
            tracker.log_evaluation(rows)

    append = log_evaluation  # a RunWriter's name for it: the driver writes to either

    def close(self) -> None:
        for tracker in self.trackers:
            close = getattr(tracker, "close", None)
            if close is not None:
                close()
        self.trackers = []


def read_state(run_dir: Path) -> dict:
    """RUN/trackers.json ({} when missing or unreadable)."""
    try:
        data = json.loads((Path(run_dir) / STATE_FILE).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def named_values(rows: list[dict], columns, prefix: str = "") -> dict:
    """The mean over seeds of each of ``columns`` in ``rows`` (NaN ones left out), keyed
    by ``prefix`` + the column."""
    means = {}
    for name in columns:
        values = [row[name] for row in rows if not math.isnan(row[name])]
        if values:
            means[prefix + name] = sum(values) / len(values)
    return means


def _evaluation_columns(rows):
    return [c for c in rows[0] if c not in ("seed", "step", "wall_s")] if rows else []


def _training_columns():
    return TRAINING_COLUMNS[2:-1]


class TensorBoardTracker(Tracker):
    """TensorBoard event files, one log per seed in RUN/tb/seed_<i>. A resumed run's logs
    get a restart marker at the step after its checkpoint (``purge_step``): TensorBoard
    then hides what the interrupted process logged after it, which is logged again."""

    name = "tensorboard"

    def __init__(self, num_seeds: int, purge_step: int | None = None):
        self.num_seeds, self.purge_step, self._writers = num_seeds, purge_step, []

    def start(self, config, run_dir, previous):
        from tensorboardX import SummaryWriter

        self._writers = [SummaryWriter(str(Path(run_dir) / "tb" / f"seed_{i}"),
                                       purge_step=self.purge_step)
                         for i in range(self.num_seeds)]

    def _write(self, rows, columns, prefix):
        for row in rows:
            for name in columns:
                if math.isfinite(row[name]):  # a diverged loss is the error's to report
                    self._writers[row["seed"]].add_scalar(prefix + name, row[name], row["step"])
        for writer in self._writers:
            writer.flush()

    def log_training(self, rows):
        self._write(rows, _training_columns(), "train/")

    def log_evaluation(self, rows):
        self._write(rows, _evaluation_columns(rows), "")

    def close(self):
        for writer in self._writers:
            writer.close()


class WandbTracker(Tracker):
    """A Weights & Biases run (project ``$WANDB_PROJECT``, default "qlearn"; named after
    the run folder, its files in RUN/wandb), given the resolved config; its x-axis is
    ``env_step``. ``WANDB_MODE=offline`` logs without an account (``wandb sync`` later)."""

    name = "wandb"

    def start(self, config, run_dir, previous):
        import wandb

        run_id = (previous or {}).get("id") or secrets.token_hex(4)
        folder = None if run_dir is None else Path(run_dir) / "wandb"  # W&B's own name
        made = folder is not None and not folder.exists()
        try:
            self.run = wandb.init(project=os.environ.get("WANDB_PROJECT", "qlearn"),
                                  name=None if run_dir is None else Path(run_dir).name,
                                  config=config, id=run_id, resume="allow",
                                  dir=None if run_dir is None else str(run_dir))
        except Exception as error:
            if made:
                shutil.rmtree(folder, ignore_errors=True)
            raise ConfigError("track", "wandb", f"W&B could not start a run ({error})") \
                from None
        self.run.define_metric("env_step")
        self.run.define_metric("*", step_metric="env_step")
        return {"id": run_id}

    def log_training(self, rows):
        self.run.log({"env_step": rows[0]["step"],
                      **named_values(rows, _training_columns(), "train/")})

    def log_evaluation(self, rows):
        self.run.log({"env_step": rows[0]["step"], **named_values(rows, _evaluation_columns(rows))})

    def close(self):
        self.run.finish()


class MLflowTracker(Tracker):
    """An MLflow run in experiment ``$MLFLOW_EXPERIMENT_NAME`` (default "qlearn") of the
    store ``$MLFLOW_TRACKING_URI`` names, else MLflow's own local default (mlflow.db and
    mlruns/ in the working directory, what ``mlflow ui`` opens there); the resolved
    config as its parameters (flattened, ``agent.learning_rate``), metrics by env step."""

    name = "mlflow"

    def start(self, config, run_dir, previous):
        from mlflow.entities import Param
        from mlflow.tracking import MlflowClient

        try:
            self.client = MlflowClient()
            name = os.environ.get("MLFLOW_EXPERIMENT_NAME", "qlearn")
            experiment = self.client.get_experiment_by_name(name)
            experiment_id = experiment.experiment_id if experiment is not None else \
                self.client.create_experiment(name)
            run_id = (previous or {}).get("run_id")
            if run_id is not None:
                self.client.update_run(run_id, status="RUNNING")
            else:
                run_id = self.client.create_run(
                    experiment_id, run_name=None if run_dir is None else Path(run_dir).name
                ).info.run_id
                params = [Param(k, str(v)[:6000]) for k, v in _flatten(config).items()]
                for i in range(0, len(params), 100):  # MLflow takes 100 per batch
                    self.client.log_batch(run_id, params=params[i:i + 100])
        except Exception as error:
            raise ConfigError("track", "mlflow", f"MLflow could not start a run "
                              f"({type(error).__name__}: {error})") from None
        self.run_id = run_id
        return {"run_id": run_id}

    def _log(self, step, values):
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        self.client.log_batch(self.run_id, metrics=[Metric(k, v, now, int(step))
                                                    for k, v in values.items()])

    def log_training(self, rows):
        self._log(rows[0]["step"], named_values(rows, _training_columns(), "train/"))

    def log_evaluation(self, rows):
        self._log(rows[0]["step"], named_values(rows, _evaluation_columns(rows)))

    def close(self):
        self.client.set_terminated(self.run_id)


def _flatten(data: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def training_rows(metrics: dict, steps: int, seconds: float, wall_s: float) -> list[dict]:
    """One training.csv row per seed from a chunk's metrics (arrays [num_seeds]: step,
    train_loss, train_abs_td, updates, epsilon, learning_rate; a missing one is NaN):
    ``steps`` env steps of each seed and the chunk's gradient steps over ``seconds``."""
    seeds = len(metrics["step"])
    value = lambda name, i: float(metrics[name][i]) if name in metrics else math.nan
    seconds = max(seconds, 1e-9)
    updates = sum(value("updates", i) for i in range(seeds))
    return [{"seed": i, "step": int(metrics["step"][i]), "loss": value("train_loss", i),
             "abs_td": value("train_abs_td", i), "epsilon": value("epsilon", i),
             "learning_rate": value("learning_rate", i), "updates": value("updates", i),
             "env_steps_per_s": round(steps * seeds / seconds, 1),
             "updates_per_s": round(updates / seconds, 1), "wall_s": round(wall_s, 3)}
            for i in range(seeds)]
