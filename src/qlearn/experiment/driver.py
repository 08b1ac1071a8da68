"""The driver that owns a run: signals, divergence checks, checkpoints, metrics sinks,
progress and resume, around any loop's ``Trainer`` (``qlearn.loops.skeleton``).

``drive(trainer, ...)`` runs the trainer chunk by chunk through its one callback point
and, after every chunk, appends the evaluation rows (metrics.csv, TensorBoard, the
caller's ``on_chunk``), checks that nothing diverged, writes a full checkpoint when one is
due (every ``checkpoint_period`` env steps, at the end, and when SIGINT/SIGTERM asked the
run to stop), and finally writes the final and best parameters. ``resume`` and
``run_trial`` (a sweep's trial, whose folder another process writes) start from a
checkpoint and go through the same ``drive``.

A run folder has one writer: ``drive`` (and ``resume``) hold its lock
(``hold_run_folder``) for the life of the run, taken before anything is written; a fresh
run refuses a folder that already holds one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from qlearn.errors import (RunFolderError, RunWriteError,
                           TrainingDiverged, TrainingInterrupted, os_error_message)
from qlearn.experiment import checkpoint, early_stop, interrupts, trackers
from qlearn.experiment.checkpoint import checkpoint_files, newest_intact, \
    write_run_checkpoint
from qlearn.experiment.clock import process_seconds
from qlearn.experiment.configs import comparable, configs_from_dict
from qlearn.experiment.early_stop import StopRule
from qlearn.experiment.preflight import check_memory, warn_cannot_learn
from qlearn.experiment.progress import ProgressBar
from qlearn.experiment.results import TrainResult, is_finished, write_final
from qlearn.experiment.run_folder import RunWriter, check_output_path, \
    folder_config, hold, read_config, rows_from_metrics, same_config
from qlearn.loops import select, skeleton

# The lock every writer of a run folder holds (train, resume, sweep trials, Ape-X):
# ``with hold_run_folder(path): ...`` (``qlearn.experiment.run_folder.hold``).
hold_run_folder = hold

# The agent fields a divergence's message names (what to change to avoid it).
_DIVERGENCE_FIELDS = ("learning_rate", "max_grad_norm")


# The StopRequests of the drives running in this process (the CLI's watchdog reads them).
ACTIVE: list["StopRequest"] = []


class StopRequest:
    """Turns SIGINT/SIGTERM into a stop of the run.

    Until the run's first chunk in this process has ended (building, compiling) there is
    nothing new to save: the signal raises TrainingInterrupted at once, abandoning the
    compile (the folder keeps what it had: a fresh run's start, or the checkpoint the
    run resumed from). After that it asks the run to stop after the current chunk (a
    chunk lasts about ``skeleton.CHUNK_SECONDS``), with a checkpoint first; a second
    SIGINT raises KeyboardInterrupt at once (the last checkpoint stays intact).
    Handlers are installed only in the main thread (and only when ``enabled``) and
    restored on exit.

    Attributes:
      signum: the signal that asked for the stop, or None.
      started: whether a chunk has ended (signals then wait for the next chunk's end).
      step: the env step the run stands at (what an early TrainingInterrupted names).
      checkpoint: the checkpoint file the run stands at, or None.
    """

    def __init__(self, enabled: bool = True, step: int = 0, checkpoint=None):
        self.signum = None
        self.enabled = enabled
        self.started = False
        self.step, self.checkpoint = step, checkpoint
        self._previous = {}

    def _handle(self, signum, frame):
        second = self.signum is not None and signum == signal.SIGINT
        if (second or not self.started) and interrupts.defer(signum, frame):
            return  # inside a gc callback, which would drop the exception: sent again
        if second:
            raise KeyboardInterrupt
        self.signum = signum
        if not self.started:
            raise TrainingInterrupted(signum, self.step, self.checkpoint)

    def __enter__(self):
        if self.enabled and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        ACTIVE.append(self)
        return self

    def __exit__(self, *exc):
        ACTIVE.remove(self)
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False


def stopping_at_chunk_end() -> bool:
    """Whether a run in this process will answer a signal at its next chunk's end."""
    return any(stop.started and stop._previous for stop in ACTIVE)


def load_state(trainer, path, refusal: str, data: bytes | None = None):
    """(state, header) of the full checkpoint ``path`` (or its bytes ``data``), refused
    with a RunFolderError when written for another configuration than ``trainer``'s."""
    folder = Path(path).parent if data is None else None  # where a loop keeps its replay
    tree, header = checkpoint.load(path, trainer.state_template(folder), data)
    expected = folder_config(trainer.agent_config, trainer.train_config, trainer.extra_config)

    def state_config(data):  # what the state depends on (a stop rule does not change it)
        data = comparable(data) if isinstance(data, dict) else None
        return data if data is None else {k: v for k, v in data.items() if k != "stop"}

    if header.get("kind") != "run" or state_config(header.get("config")) != \
            state_config(expected):
        raise RunFolderError(f"{path}: checkpoint was written for another configuration; "
                             f"{refusal}")
    return trainer.restore_state(tree, folder), header


def drive(trainer, out=None, progress: bool = False, tensorboard: bool = True,
          on_chunk: Callable[[list[dict]], None] | None = None, state=None, rows=None,
          wall_offset: float = 0.0, checkpoint_sink=None, handle_signals: bool = True,
          extra_config: dict | None = None, resuming: bool = False,
          resumed_from=None, stop_rule: StopRule | None = None, env=None,
          track=None) -> TrainResult:
    """Run ``trainer`` to its end and own everything around it.

    Args:
      trainer: any loop's ``Trainer`` (configs validated).
      out: run folder to write, or None (nothing written).
      progress: show a progress bar on stderr.
      tensorboard: write TensorBoard event files into the run folder.
      on_chunk: called with the new metrics rows after every evaluation; returning
        False (or raising StopTraining) ends the run early (``early_stop``).
      state: a resumed run's trainer state, from its checkpoint.
      rows: the metrics rows written before that checkpoint.
      wall_offset: the wall-clock seconds the run had taken at that checkpoint.
      checkpoint_sink: ``(step, data)``: also given every full checkpoint's file bytes.
      handle_signals: turn SIGINT/SIGTERM into a checkpoint and TrainingInterrupted.
      extra_config: more top-level entries for config.json (a distributed run's options).
      resuming: ``out`` already holds this run (a resume); otherwise a folder holding a
        run is refused.
      resumed_from: the checkpoint file ``state`` came from (named if the run diverges
        before writing another).
      stop_rule: end the run once an evaluation return is reached (``early_stop``); it
        is recorded in config.json.
      env: the env object given in Python, kept on the result (its ``policy``).
      track: more trackers for every chunk's and evaluation's rows ("wandb", "mlflow",
        tracker objects: ``qlearn.experiment.trackers``), started before the first.
    Returns:
      TrainResult.
    Raises:
      RunFolderError: ``out`` holds a run (and not ``resuming``) or another process
        writes it; ConfigError: ``out`` cannot be created; ResourceError: the run's state
        would not fit in memory. All before anything is written.
      RunWriteError: the folder could not be written once training had begun.
      TrainingInterrupted: SIGINT/SIGTERM arrived (a checkpoint was written first).
      TrainingDiverged: NaN or inf in the loss, Q-values or parameters.
    """
    out = None if out is None else check_output_path(out)
    check_memory(trainer)  # before anything is allocated or written
    track = trackers.resolve(track)
    fresh = state is None and not resuming
    with contextlib.nullcontext() if out is None else \
            claim(out, run_config(trainer, extra_config, stop_rule) if fresh else None):
        result = _drive(trainer, out, progress, tensorboard, on_chunk, state, rows,
                        wall_offset, checkpoint_sink, handle_signals, extra_config,
                        resuming, resumed_from, stop_rule, track)
    result.env = env
    return result


def run_config(trainer, extra_config: dict | None = None,
               stop_rule: StopRule | None = None) -> dict:
    """What a trainer's run folder's config.json holds (``folder_config``)."""
    return folder_config(trainer.agent_config, trainer.train_config,
                         extra_config or trainer.extra_config, stop_rule)


@contextlib.contextmanager
def claim(out, config: dict | None = None):
    """Hold the run folder ``out`` (its lock; nothing when None) for the ``with`` block.
    With ``config`` (what config.json will hold), for a fresh run of it: a folder that
    holds another run is refused (RunFolderError).

    A folder this same run left before its first checkpoint (its first write failed, or
    it was killed early) holds nothing to keep: it is accepted again, its partial
    metrics, TensorBoard logs and tracker ids (a new W&B or MLflow run) cleared.
    ``train`` claims its folder before building anything, so that a folder in use is
    refused at once."""
    if out is None:
        yield None
        return
    out = check_output_path(out)
    with hold(out):
        if config is not None and (out / "config.json").exists():
            if not _left_unstarted(out, config):
                raise RunFolderError(f"{out}: already holds a run; choose another folder, "
                                     f"or continue it with resume")
            shutil.rmtree(out / "tb", ignore_errors=True)
            for name in ("metrics.csv", "training.csv", trackers.STATE_FILE):
                (out / name).unlink(missing_ok=True)
        yield out


def _left_unstarted(out: Path, config: dict) -> bool:
    """Whether ``out`` holds only what a run of ``config`` writes before its first
    checkpoint (config.json equal, or cut short: a failed first write)."""
    if checkpoint_files(out) or is_finished(out):
        return False
    return same_config(out, config) is not False


def _drive(trainer, out, progress, tensorboard, on_chunk, state, rows, wall_offset,
           checkpoint_sink, handle_signals, extra_config, resuming, resumed_from,
           stop_rule, track):
    """``drive``, its folder (if any) held."""
    agent_config, train_config = trainer.agent_config, trainer.train_config
    if state is None and not resuming:
        warn_cannot_learn(agent_config, train_config)
    config = run_config(trainer, extra_config, stop_rule)
    out = Path(out) if out is not None else None
    saved = {"step": 0 if state is None else int(jax.device_get(trainer.view(state).step)[0]),
             "path": None if resumed_from is None else Path(resumed_from)}
    # the run folder's files and trackers, or the trackers alone for a run without one
    writer = RunWriter(out, config, tensorboard, rows, trackers=track,
                       resumed_step=None if state is None else saved["step"]) \
        if out is not None else trackers.Fanout(track, config) if track else None
    rows = list(rows or [])
    bar = ProgressBar(train_config.total_steps) if progress else None
    pace = {"step": saved["step"], "time": time.perf_counter()}  # the last chunk's end
    stop = StopRequest(handle_signals, saved["step"], saved["path"])
    watch = early_stop.Watch(stop_rule, on_chunk, rows)
    checkpointing = out is not None or checkpoint_sink is not None

    def record(state, metrics):
        stop.started = True  # a chunk has ended: from now on a signal waits for a checkpoint
        step = int(metrics["step"][0])
        wall = wall_offset + process_seconds()
        now = time.perf_counter()
        if writer is not None:
            writer.log_training(trackers.training_rows(metrics, step - pace["step"],
                                                       now - pace["time"], wall))
        pace.update(step=step, time=now)
        if metrics["evaluated"].any():
            new = rows_from_metrics(metrics, wall)
            rows.extend(new)
            if writer is not None:
                writer.append(new)
            if bar is not None:
                bar.update(step, float(np.nanmean(metrics["eval_return_mean"])))
            watch.evaluated(new)
        skeleton.check_finite(metrics, step, saved["path"])
        period = train_config.checkpoint_period
        due = skeleton.crossed(saved["step"], step, period) or step >= trainer.final_step
        ending = stop.signum is not None or watch.reason is not None
        if checkpointing and (due or ending):
            header = {"kind": "run", "config": config, "step": step, "rows": rows,
                      "wall_s": wall}
            # a loop that cannot resume keeps what it can: parameters and best parameters
            tree = trainer.checkpoint_tree(state, out / "checkpoints" if out else None) \
                if trainer.resumable else trainer.view(state)
            data = checkpoint.dumps(tree, header)
            if out is not None:
                saved["path"] = write_run_checkpoint(out, step, data,
                                                     train_config.keep_checkpoints)
            if checkpoint_sink is not None:
                checkpoint_sink(step, data)
            saved["step"] = step
        if stop.signum is not None:
            raise TrainingInterrupted(stop.signum, step, saved["path"] if out else None)
        if watch.reason is not None:
            raise early_stop.EndedEarly(state, step)

    try:
        with bar or contextlib.nullcontext(), stop:
            try:
                state, _ = trainer.run(record, state=state)
            except early_stop.EndedEarly as ended:
                state = ended.state
                if out is not None:
                    early_stop.write_stopped(out, ended.step, watch.reason)
            except TrainingDiverged as error:  # named with the values to change
                fields = dataclasses.asdict(agent_config)
                raise error.with_settings({name: fields[name] for name in _DIVERGENCE_FIELDS
                                           if name in fields}) from None
        view = trainer.view(state)
        params, best_params = jax.device_get((view.agent.params, view.book.best_params))
        result = TrainResult(agent_config, train_config, rows, params, best_params, out,
                             stopped_early=watch.reason)
        if out is not None:
            write_final(out, result)
    except OSError as error:
        kept = f"the last checkpoint written is {saved['path']}" if saved["path"] else \
            "no checkpoint was written"
        raise RunWriteError(f"{os_error_message(error)}; the run stopped; {kept}") from None
    finally:
        if writer is not None:
            writer.close()
    return result


def resume(run_dir: str | Path, progress: bool = False, tensorboard: bool = True,
           on_chunk: Callable[[list[dict]], None] | None = None, env=None,
           track=None) -> TrainResult:
    """Continue a run from its newest full checkpoint, exactly as if never interrupted.

    The configs come from the folder's config.json, so nothing is given twice. The
    newest intact checkpoint is loaded (a damaged one is skipped with a warning, for the
    one before it); the run then goes on from that env step with the same random keys,
    replay and optimiser state, so its metrics and final parameters equal those of a run
    never stopped. A run stopped before its first checkpoint starts again from step 0.
    An Ape-X run starts its actors and replay shards again. ``qlearn.resume`` and
    ``qlearn.api.resume`` are this function.

    Args:
      run_dir: the folder of a run started by ``train`` with ``out=`` (or ``qlearn
        train --out``).
      progress: show a progress bar on stderr.
      tensorboard: go on writing TensorBoard event files into the run folder.
      on_chunk: called with the new metrics rows after every evaluation.
      env: the env object of a run given one that config.json cannot name (``load``).
      track: its trackers (``drive``); None: the named ones the run was logging to
        (RUN/trackers.json: the same W&B or MLflow run goes on).

    Returns:
      TrainResult of the whole run, the rows before the checkpoint included.

    Raises:
      RunFolderError: not a run folder, a config.json that cannot be read, a run whose
        trainer cannot resume, a checkpoint of another configuration, or no intact
        checkpoint left; also when another process holds the folder.
      TrainingInterrupted: SIGINT/SIGTERM arrived again (a checkpoint was written first).
      TrainingDiverged: NaN or inf in the loss, Q-values or parameters.
    """
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    agent_config, train_config = configs_from_dict(config, run_dir, env)
    if track is None:
        track = [name for name in trackers.read_state(run_dir) if name in trackers.NAMED]
    rule = early_stop.rule_from_config(config)
    stopped = early_stop.read_stopped(run_dir)
    if stopped is not None:
        raise RunFolderError(f"{run_dir}: stopped early at step {stopped['step']} "
                             f"({stopped['reason']}); nothing to resume: train a new run to "
                             f"go further")
    with hold(run_dir):  # before anything is built: a folder in use is refused at once
        if "distributed" in config:  # an Ape-X run: its actors and shards start again
            from qlearn.distributed import apex

            trainer = apex.trainer_from_config(agent_config, train_config,
                                               config["distributed"])
        else:
            trainer = select.make_trainer(agent_config, train_config, env)
        try:
            found = checkpoint_files(run_dir)
            if not found and not is_finished(run_dir):
                # it stopped before its first checkpoint: start it as a fresh run would
                return drive(trainer, run_dir, progress, tensorboard, on_chunk, resuming=True,
                             stop_rule=rule, env=env, track=track)
            if not trainer.resumable:
                raise RunFolderError(f"{run_dir}: runs of {type(trainer).__name__} cannot "
                                     f"resume; start a new run")
            refusal = f"refusing to resume {run_dir} from it"
            loaded = newest_intact(reversed(found),
                                   lambda path: load_state(trainer, path, refusal))
            if loaded is None:
                raise RunFolderError(f"{run_dir}: no intact checkpoint to resume from")
            path, (state, header) = loaded
            return drive(trainer, run_dir, progress, tensorboard, on_chunk, state=state,
                         rows=header["rows"], wall_offset=header["wall_s"], resuming=True,
                         resumed_from=path, stop_rule=rule, env=env, track=track)
        finally:
            trainer.close()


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
      agent_config: the validated agent config (``make_configs``).
      train_config: the validated ``TrainConfig`` (``make_configs``).
      checkpoint_data: the bytes of a full checkpoint of this configuration to continue
        from, or None to start afresh (a host-loop trial's checkpoint holds its whole
        replay).
      emit: called with each event.
      handle_signals: turn SIGINT/SIGTERM into a checkpoint and TrainingInterrupted (main
        thread only); off in a Ray worker, which Ray itself stops.
    Returns:
      TrainResult with ``run_dir`` None.
    """
    trainer = select.make_trainer(agent_config, train_config)
    state, rows, wall, step = None, [], 0.0, 0
    if checkpoint_data is not None and trainer.resumable:
        state, header = load_state(trainer, "checkpoint", "refusing to resume from it",
                                   checkpoint_data)
        rows, wall, step = header["rows"], header["wall_s"], header["step"]
    emit(("start", list(rows), step))
    return drive(trainer, None, False, False, lambda new: emit(("rows", new)), state=state,
                 rows=rows, wall_offset=wall,
                 checkpoint_sink=lambda step, data: emit(("checkpoint", step, data)),
                 handle_signals=handle_signals)
