"""A sweep trial's run folder, written by the sweep's process from the trial's events
(``qlearn.experiment.driver.run_trial``), and what a trial needs from that process: the
bytes of its checkpoint, the compilation cache its Ray worker uses."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from pathlib import Path

import jax

from qlearn.agents.registry import algo_name
from qlearn.experiment import checkpoint
from qlearn.experiment.compile_cache import enable_compilation_cache
from qlearn.experiment.driver import hold_run_folder, write_run_checkpoint
from qlearn.experiment.results import TrainResult, write_final
from qlearn.experiment.run_folder import RunWriter, config_dict


class TrialFolder:
    """A trial's run folder, written by the driver from the trial's events
    (``run_trial``) and final result; its lock is held (on ``locks``, an ExitStack the
    sweep closes) from the trial's first event on."""

    def __init__(self, run_dir: Path, agent_config, train_config, tensorboard: bool,
                 locks: contextlib.ExitStack):
        self.run_dir = run_dir
        self.locks = locks
        self.locked = False
        self.config = config_dict(algo_name(agent_config), agent_config, train_config)
        self.keep = train_config.keep_checkpoints
        self.tensorboard = tensorboard
        self.writer = None
        self.step = 0

    def apply(self, event: tuple) -> None:
        kind = event[0]
        if not self.locked:
            self.locks.enter_context(hold_run_folder(self.run_dir))
            self.locked = True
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


def worker_setup():
    """What a Ray worker runs before a trial: the driver's JAX compilation cache folder,
    if it uses one (a path of the worker's machine; harmless where it does not exist)."""
    path = jax.config.jax_compilation_cache_dir
    return functools.partial(enable_compilation_cache, path) if path else None


def intact_bytes(path: Path) -> bytes:
    """A checkpoint file's bytes, its checksum verified (CorruptFileError otherwise)."""
    data = path.read_bytes()
    checkpoint.verify(path, data)
    return data
