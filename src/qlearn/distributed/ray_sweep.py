"""The Ray executor of a sweep (``qlearn sweep --backend ray``): each trial a Ray task.

Ray comes from ``qlearn.distributed.ray_runtime`` (an optional extra); without it the
sweep stops in one line naming ``--backend``.

How a trial runs (``run``):
- Each trial is one ``ray.remote`` task with the trial's ``num_cpus`` / ``num_gpus``,
  ``max_retries`` (a killed or lost worker) and ``retry_exceptions`` (an exception in
  the trial, divergence excepted: it is deterministic and comes back as a result).
- Run folders are written by the driver only. A task writes no file: everything a run
  folder gets (the metrics rows after every evaluation, the bytes of every full
  checkpoint) goes, in order, to a small relay actor (``_Relay``, no CPU reserved),
  which the driver drains about twice a second into the trial folders. The task
  returns the final result (rows, final and best parameters).
- The relay also keeps each trial's newest checkpoint in memory. A retried task asks it
  first, and resumes from that checkpoint exactly (same results as a run never
  interrupted), else from the checkpoint the driver found on disk (a re-run of an
  interrupted sweep), else from the start. The relay lives as long as the sweep's
  driver; on a cluster it holds one checkpoint per running trial in memory.
- A search that decides while trials run (Optuna's pruner: ``judge``) gets every
  evaluation on the driver; the task waits at each evaluation for the driver's verdict
  (kept by the relay under the trial and env step, so a retried task finds it) and ends
  cleanly when told to stop. A trial's course then depends only on its own values and
  the verdicts, never on how fast the driver answers. New trials can be added as others
  end (``more``), up to as many at once as the cluster's CPUs allow.
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Callable

from qlearn.distributed import ray_runtime
from qlearn.errors import StopTraining, TrainingDiverged

_VERDICT_POLL_S = 0.05  # how often a task waiting for a verdict asks the relay


def require():
    """The ray module; a ConfigError for --backend when it is not installed."""
    return ray_runtime.require("backend", "ray")


def _trial_task(trial_fn, name, agent_config, train_config, checkpoint_data, relay, setup,
                judged=False):
    """One trial on a Ray worker (see the module docstring)."""
    ray = require()

    if setup is not None:
        setup()

    newest = ray.get(relay.latest.remote(name))
    crash = ray.get(relay.take_crash.remote(name))

    def emit(event):
        ray.get(relay.put.remote(name, event))
        if crash and event[0] == "checkpoint":
            os._exit(1)  # test hook: this worker dies once, after its first checkpoint
        if judged and event[0] == "rows":
            step = int(event[1][-1]["step"])
            while (reason := ray.get(relay.verdict.remote(name, step))) is None:
                time.sleep(_VERDICT_POLL_S)
            if reason:
                raise StopTraining(reason)

    try:
        return trial_fn(agent_config, train_config,
                        newest if newest is not None else checkpoint_data, emit,
                        handle_signals=False)
    except TrainingDiverged as error:  # deterministic: returned as its message, not retried
        return str(error)


def _relay_class():
    """The relay actor's class, made here so that Ray ships it by value: its worker then
    imports nothing of qlearn (no JAX), which saves seconds of CPU per sweep."""

    class _RelayState:
        """Events from the tasks to the driver, and each trial's newest checkpoint."""

        def __init__(self, crash_once=()):
            self.events = []
            self.newest = {}
            self.crash = set(crash_once)
            self.verdicts = {}

        def judge(self, name, step, reason):
            self.verdicts[(name, step)] = reason

        def verdict(self, name, step):
            return self.verdicts.get((name, step))

        def put(self, name, event):
            self.events.append((name, event))
            if event[0] == "checkpoint":
                self.newest[name] = event[2]

        def latest(self, name):
            return self.newest.get(name)

        def take_crash(self, name):
            if name in self.crash:
                self.crash.discard(name)
                return True
            return False

        def drain(self):
            events, self.events = self.events, []
            return events

    return _RelayState


def run(jobs, trial_fn: Callable, on_event: Callable, on_done: Callable, *,
        address: str | None = None, num_cpus: float = 1.0, num_gpus: float = 0.0,
        max_retries: int = 3, crash_once=(), setup: Callable | None = None,
        poll_s: float = 0.5, more: Callable | None = None,
        judge: Callable | None = None) -> None:
    """Run every job as a Ray task; events and results come back to the caller.

    Args:
      jobs: (name, agent_config, train_config, checkpoint_data) per trial.
      trial_fn: ``api.run_trial`` (importable on the workers).
      on_event(name, event): called on the driver with each trial event, in order.
      on_done(name, outcome): called on the driver with each trial's TrainResult, or a
        line saying why it failed (divergence, or Ray's error after the retries).
      address: a Ray cluster's address; None: RAY_ADDRESS if set, else a new local
        instance (an already initialised Ray is used as it is).
      num_cpus: CPUs each trial's task asks Ray for.
      num_gpus: GPUs each trial's task asks Ray for.
      max_retries: retries of a trial whose worker died or that raised.
      setup: called on the worker before each trial (e.g. to use the driver's JAX
        compilation cache folder, on a local instance or a shared file system).
      crash_once: names of trials whose worker exits once after its first checkpoint
        (a test of the retry path).
      more(free): more jobs to start, at most ``free`` (the tasks the cluster's CPUs
        allow beside those running), asked at the start and after each trial ends; []
        when there are none for now, and the sweep ends once none run.
      judge(name, event): called on the driver after ``on_event`` with each "rows"
        event; a non-empty string stops that trial at this evaluation (its reason),
        "" lets it go on. The task waits for it.
    """
    ray = require()
    started = ray_runtime.connect("backend", "ray", address)
    try:
        relay = ray.remote(num_cpus=0)(_relay_class()).remote(list(crash_once))
        task = ray.remote(_trial_task).options(
            num_cpus=num_cpus, num_gpus=num_gpus, max_retries=max_retries,
            retry_exceptions=True)
        refs = {}

        def start(new_jobs):
            for name, agent_config, train_config, data in new_jobs:
                refs[task.remote(trial_fn, name, agent_config, train_config, data, relay,
                                 setup, judge is not None)] = name
            return [ref for ref in refs if ref not in finished]

        finished: set = set()
        slots = max(1, int(ray.cluster_resources().get("CPU", 1) // max(num_cpus, 1e-9)))
        pending = start(list(jobs) + (more(max(0, slots - len(jobs))) if more else []))
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1, timeout=poll_s)
                for name, event in ray.get(relay.drain.remote()):
                    on_event(name, event)
                    if judge is not None and event[0] == "rows":
                        relay.judge.remote(name, int(event[1][-1]["step"]),
                                           judge(name, event) or "")
                for ref in done:
                    finished.add(ref)
                    try:
                        outcome = ray.get(ref)
                    except ray.exceptions.RayError as error:
                        lines = str(error).strip().splitlines()
                        outcome = f"{type(error).__name__} after {max_retries} retries: " \
                                  f"{lines[-1] if lines else ''}"
                    on_done(refs[ref], outcome)
                if done and more is not None:
                    pending = start(more(max(0, slots - len(pending))))
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            # what the cancelled tasks had sent is still written
            time.sleep(0.1)
            with contextlib.suppress(Exception):
                for name, event in ray.get(relay.drain.remote()):
                    on_event(name, event)
            raise
        finally:
            ray.kill(relay)
    finally:
        if started:
            ray_runtime.shutdown()
