"""A run folder and what is written into it.

Layout::

    RUN/
      config.json         resolved configuration (agent, train, format version)
      metrics.csv         one row per evaluation per seed, appended after every chunk
      training.csv        one row per chunk per seed (``trackers.TRAINING_COLUMNS``)
      tb/seed_<i>/        TensorBoard event files, one folder per seed
      trackers.json       what the W&B or MLflow tracker needs to find its run again
      wandb/              W&B's local files (with ``track="wandb"``)
      checkpoints/step_<N>.ckpt   full state of the run at env step N (the newest K kept)
      checkpoints/final.msgpack   final parameters of every seed (stacked on axis 0)
      checkpoints/best.msgpack    parameters of each seed's best greedy evaluation
      learning_curve.png  mean eval return over seeds with a min-max band
      .lock               held (fcntl) by the one process writing the run; it names its pid

Every writer of a run folder (train, resume, a sweep's trials, Ape-X) holds its lock
(``hold``) for the life of the run, taken before anything is written; a second writer is
refused in one line naming the holder's pid.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import io
import json
import math
import os
import threading
from pathlib import Path

from qlearn._version import __version__
from qlearn.errors import ConfigError, RunFolderError

FORMAT_VERSION = 1
LOCK_NAME = ".lock"
METRIC_COLUMNS = ("seed", "step", "eval_return_mean", "eval_return_std", "avg_max_q",
                  "train_episode_return", "loss", "epsilon", "q_estimate", "true_return",
                  "overestimation", "start_q", "start_return", "start_overestimation",
                  "wall_s")


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` beside ``path`` and rename it into place (never half-written: on
    any failure, a full or read-only disk, the temporary file is removed and the error
    raised)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(error, OSError) and not error.filename:
            raise named(error, path) from None
        raise


def named(error: OSError, path) -> OSError:
    """``error`` (a failed write, which names no file) naming ``path``."""
    return type(error)(error.errno, error.strerror or str(error), str(path))


def check_output_path(path, field: str = "out") -> Path:
    """``path`` as a Path that a folder or file can be created at, or a one-line
    ConfigError naming ``field``: not empty, no existing part of it a file (unless it is
    the last), every name within the filesystem's limit, the nearest existing folder
    writable."""
    if path is None or str(path) == "":
        raise ConfigError(field, "" if path is None else str(path), "must be a path (an "
                          "empty path would write into the current folder)")
    path = Path(path)
    existing = path.absolute()
    while True:
        try:
            if existing.exists() or existing == existing.parent:
                break
        except OSError:  # a name too long to look up
            pass
        existing = existing.parent
    parent = existing if existing.is_dir() else existing.parent
    if not existing.is_dir() and existing != path.absolute():
        raise ConfigError(field, str(path), f"{existing} is a file, not a folder")
    try:
        longest = os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        longest = 255
    for part in path.parts:
        if len(os.fsencode(part)) > longest:
            raise ConfigError(field, f"{str(path)[:60]}...", f"the name {part[:20]}... is "
                              f"{len(os.fsencode(part))} bytes; this filesystem allows "
                              f"{longest}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(field, str(path), f"{parent} is not writable")
    return path


_HELD: dict[str, list] = {}  # resolved run folder -> [lock file, holds]
_HELD_LOCK = threading.Lock()


@contextlib.contextmanager
def hold(run_dir):
    """Hold the run folder's lock (creating the folder) for the ``with`` block.

    The lock is RUN/.lock, locked exclusively with ``fcntl.flock`` and naming this
    process's pid; the operating system releases it when the process ends, however it
    ends. Holding it again in the same process nests. Another process holding it is a
    RunFolderError naming its pid.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: is a file, not a run folder")
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    key = str(run_dir.resolve())
    with _HELD_LOCK:
        held = _HELD.get(key)
        if held is None:
            lock_file = open(run_dir / LOCK_NAME, "a+")
            try:
                fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                lock_file.seek(0)
                holder = lock_file.read().strip() or "unknown"
                lock_file.close()
                raise RunFolderError(
                    f"{run_dir}: in use by another qlearn process (pid {holder}); wait for "
                    f"it to end, or stop it, or choose another folder") from None
            lock_file.seek(0)
            lock_file.truncate()
            lock_file.write(f"{os.getpid()}\n")
            lock_file.flush()
            held = _HELD[key] = [lock_file, 0]
        held[1] += 1
    failed = True
    try:
        yield run_dir
        failed = False
    finally:
        with _HELD_LOCK:
            held[1] -= 1
            if held[1] == 0:
                del _HELD[key]
                with contextlib.suppress(OSError):
                    held[0].truncate(0)
                    if failed and created and [p.name for p in run_dir.iterdir()] == [LOCK_NAME]:
                        (run_dir / LOCK_NAME).unlink()  # refused before writing: leave no
                        run_dir.rmdir()                 # empty folder behind
                fcntl.flock(held[0], fcntl.LOCK_UN)
                held[0].close()


def versioned(data: dict) -> dict:
    """``data`` headed by the folder format and qlearn versions (what config.json holds)."""
    return {"format_version": FORMAT_VERSION, "qlearn_version": __version__, **data}


def config_dict(algo: str, agent_config, train_config) -> dict:
    """The resolved configuration as JSON-ready data."""
    return versioned({
        "algo": algo,
        "train": dataclasses.asdict(train_config),
        "agent": dataclasses.asdict(agent_config),
    })


def folder_config(agent_config, train_config, extra_config: dict | None = None,
                  stop_rule=None) -> dict:
    """What config.json holds for a run of these configs: ``config_dict``, then the extra
    top-level entries (a distributed run's options) and the stop rule
    (``qlearn.experiment.early_stop.StopRule``), if any."""
    from qlearn.agents.algorithms import algo_name

    stop = {} if stop_rule is None else {"stop": dataclasses.asdict(stop_rule)}
    return {**config_dict(algo_name(agent_config), agent_config, train_config),
            **(extra_config or {}), **stop}


def write_config(run_dir: Path, config: dict) -> None:
    """Write RUN/config.json atomically (``config`` as made by versioned or config_dict)."""
    write_atomic(Path(run_dir) / "config.json", json.dumps(config, indent=2).encode())


def read_config(run_dir: Path) -> dict:
    """Read RUN/config.json; a missing or corrupt file is a one-line RunFolderError."""
    path = Path(run_dir) / "config.json"
    if Path(run_dir).exists() and not Path(run_dir).is_dir():
        raise RunFolderError(f"{run_dir}: is a file, not a run folder")
    try:
        data = json.loads(path.read_bytes().decode())
    except FileNotFoundError:
        raise RunFolderError(f"{run_dir}: not a run folder (no config.json)") from None
    except json.JSONDecodeError as e:
        raise RunFolderError(f"{path}: corrupt JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise RunFolderError(f"{path}: corrupt (not UTF-8 text)") from None
    except OSError as e:
        raise RunFolderError(f"{path}: cannot be read ({e.strerror or e})") from None
    if not isinstance(data, dict):
        raise RunFolderError(f"{path}: not a qlearn config (a JSON {type(data).__name__}, "
                             f"not an object)")
    if data.get("format_version") != FORMAT_VERSION:
        raise RunFolderError(f"{path}: format_version {data.get('format_version')!r} is not "
                         f"the supported {FORMAT_VERSION}")
    return data


def same_config(run_dir: Path, config: dict) -> bool | None:
    """Whether RUN/config.json holds ``config`` (the library version aside): None when it
    is missing or cut short (empty, or not whole JSON: a first write that failed), else
    True or False."""
    from qlearn.experiment.configs import comparable

    try:
        found = json.loads((Path(run_dir) / "config.json").read_bytes().decode())
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return comparable(found) == comparable(config) if isinstance(found, dict) else False


def rows_from_metrics(metrics: dict, wall_s: float) -> list[dict]:
    """One metrics row per seed from a chunk's arrays of shape [num_seeds]."""
    rows = []
    for seed in range(len(metrics["step"])):
        row = {"seed": seed}
        for name in METRIC_COLUMNS[1:-1]:
            row[name] = metrics[name][seed].item()
        row["wall_s"] = round(wall_s, 3)
        rows.append(row)
    return rows


class RunWriter:
    """Creates (or, with ``rows``, reopens) the run folder and streams metrics into it:
    evaluation rows into metrics.csv, chunk rows into training.csv
    (``trackers.TRAINING_COLUMNS``), both into TensorBoard (``tensorboard``) and the
    other ``trackers`` (``qlearn.experiment.trackers``), started before anything is
    written.

    ``rows``: metrics already recorded (a resumed run's checkpoint holds them);
    metrics.csv is rewritten to exactly these before new rows are appended, training.csv
    keeps its rows up to ``resumed_step`` (the checkpoint's step; default the last of
    ``rows``), and each TensorBoard log gets a restart marker at the step after it
    (``purge_step``): TensorBoard hides what the interrupted process logged after its
    checkpoint, which the resumed run logs again. ``columns``: those of metrics.csv,
    "seed" and "step" first and "wall_s" last (default: a DQN or QT-Opt run's; tabular
    runs have their own, ``qlearn.experiment.tabular_run``).
    """

    def __init__(self, run_dir: Path, config: dict, tensorboard: bool = True,
                 rows: list[dict] | None = None, columns: tuple[str, ...] = METRIC_COLUMNS,
                 trackers=(), resumed_step: int | None = None):
        from qlearn.experiment import trackers as tracking

        self.run_dir = Path(run_dir)
        self.columns = tuple(columns)
        last = None if rows is None else int(max((r["step"] for r in rows), default=-1)) \
            if resumed_step is None else int(resumed_step)
        chosen = list(trackers)
        if tensorboard:
            chosen.insert(0, tracking.TensorBoardTracker(config["train"]["num_seeds"],
                                                         None if last is None else last + 1))
        previous = tracking.read_state(self.run_dir) if rows is not None else {}
        self.fanout = tracking.Fanout(chosen, config, self.run_dir, previous)
        self.metrics_path = self.run_dir / "metrics.csv"
        self.training_path = self.run_dir / "training.csv"
        self.training_columns = tracking.TRAINING_COLUMNS
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_config(self.run_dir, config)
            if self.fanout.state != previous:
                write_atomic(self.run_dir / tracking.STATE_FILE,
                             json.dumps(self.fanout.state, indent=1).encode())
            _write_csv(self.metrics_path, self.columns, rows or [])
            kept = [] if last is None else [r for r in _read_rows(self.training_path)
                                            if r["step"] <= last]
            if kept or self.training_path.exists():
                _write_csv(self.training_path, self.training_columns, kept)
        except BaseException:
            self.fanout.close()
            raise

    def append(self, rows: list[dict]) -> None:
        """Append an evaluation's rows to metrics.csv (flushed) and to the trackers."""
        self._append_csv(self.metrics_path, self.columns, rows)
        self.fanout.log_evaluation(rows)

    def log_training(self, rows: list[dict]) -> None:
        """Append a chunk's rows to training.csv and to the trackers."""
        if not self.training_path.exists():
            _write_csv(self.training_path, self.training_columns, [])
        self._append_csv(self.training_path, self.training_columns, rows)
        self.fanout.log_training(rows)

    def _append_csv(self, path: Path, columns, rows: list[dict]) -> None:
        try:
            with open(path, "a", newline="") as f:
                csv.DictWriter(f, columns).writerows(rows)
                f.flush()
                os.fsync(f.fileno())
        except OSError as error:
            raise (named(error, path) if not error.filename else error) from None

    def close(self) -> None:
        self.fanout.close()


def _write_csv(path: Path, columns, rows: list[dict]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, columns)
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(path, text.getvalue().encode())


def _read_rows(path: Path) -> list[dict]:
    """The rows of a CSV file this module wrote, numbers parsed ([] when missing)."""
    try:
        with open(path, newline="") as f:
            return [{k: int(v) if k in ("seed", "step") else float(v) for k, v in row.items()}
                    for row in csv.DictReader(f)]
    except (OSError, ValueError, TypeError):
        return []


def read_metrics(run_dir: Path) -> list[dict]:
    """Rows of RUN/metrics.csv with numbers parsed; a clear RunFolderError if unreadable."""
    path = Path(run_dir) / "metrics.csv"
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is None or "step" not in reader.fieldnames:
                raise RunFolderError(f"{path}: not a qlearn metrics file (no 'step' column)")
            return [{k: float(v) if v not in ("", None) else math.nan for k, v in row.items()}
                    for row in reader]
    except FileNotFoundError:
        raise RunFolderError(f"{run_dir}: no metrics.csv") from None
    except OSError as e:
        raise RunFolderError(f"{path}: cannot be read ({e.strerror or e})") from None
    except (TypeError, ValueError) as e:
        if isinstance(e, RunFolderError):
            raise
        raise RunFolderError(f"{path}: corrupt metrics file ({e})") from None
