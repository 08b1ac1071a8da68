"""Running a sweep (``qlearn.api.sweep``): every trial's folder written by this process
from the trials' events, locally or with the trials as Ray tasks
(``qlearn.distributed.ray_sweep``), from the groups of trials trained as one program
each (the vmap backend: ``qlearn.experiment.sweep_vmap``), or as an Optuna search asks
for them (``qlearn.experiment.sweep_optuna``); then the table and figures. The spec and
its expansion are ``qlearn.experiment.sweep``'s."""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from qlearn.agents.registry import config_class
from qlearn.errors import ConfigError, TrainingDiverged, is_int, is_number, require
from qlearn.experiment import sweep as sweeps, sweep_vmap
from qlearn.experiment.configs import make_configs
from qlearn.experiment.driver import checkpoint_files, hold_run_folder, newest_intact, \
    run_trial
from qlearn.experiment.progress import ProgressBar
from qlearn.experiment.results import TrainResult, unfinished
from qlearn.experiment.run_folder import check_output_path, read_metrics, write_atomic
from qlearn.experiment.sweep_trials import TrialFolder, intact_bytes, worker_setup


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


def _run_local(jobs, on_event, on_done) -> None:
    """The local executor of a sweep: each trial in this process, one after another."""
    for name, agent_config, train_config, data in jobs:
        try:
            outcome = run_trial(agent_config, train_config, data,
                                lambda event, name=name: on_event(name, event))
        except TrainingDiverged as error:
            outcome = str(error)
        on_done(name, outcome)


def run_sweep(spec, out: str | Path, *, backend: str | None = None,
              ray_address: str | None = None, num_cpus_per_trial: float | None = None,
              num_gpus_per_trial: float | None = None, max_retries: int | None = None,
              progress: bool = False, tensorboard: bool = True,
              announce: Callable[[str], None] | None = None, _crash_once=()) -> SweepResult:
    """A grid, random or Optuna search over config values x seeds, in one folder.

    Each trial is one configuration with all its seeds vmapped in one program, in its own
    run folder ``out/runs/<NNN-name>/``; ``out`` gets sweep.json, table.csv, table.md,
    learning_curves.png and return_and_q.png (``qlearn.experiment.sweep``). Every
    trial's configuration is validated before anything is trained or written. Running
    the same sweep into the same folder again skips the finished trials and resumes
    interrupted ones from their newest checkpoint.

    Args:
      spec: a spec file (YAML or JSON), or spec data (a dict), or a parsed ``Spec``.
      out: the sweep folder.
      backend: "local" (the trials one after another in this process), "ray" (each a
        Ray task; ``pip install 'qlearn[ray]'``) or "vmap" (trials x seeds in one
        compiled program per group of trials that differ only in float fields, in this
        process: ``qlearn.experiment.sweep_vmap``; JAX-native envs only). Default: the
        spec's ``backend``, else "local". Either way only this process writes.
      ray_address: a Ray cluster to use (default $RAY_ADDRESS, else a local instance).
      num_cpus_per_trial: replaces the spec's CPUs per trial (Ray only).
      num_gpus_per_trial: replaces the spec's GPUs per trial (Ray only).
      max_retries: replaces the spec's retries of a failed trial (Ray only).
      progress: show a progress bar of the env steps of all trials.
      tensorboard: write TensorBoard files into the trial folders.
      announce: called with a one-line summary of the vmap backend's plan (how many
        programs it compiles) before anything compiles.
    Returns:
      SweepResult.
    Raises:
      ConfigError (SpecError): a bad spec, trial configuration, backend or folder.
      TrainingInterrupted: SIGINT/SIGTERM on the local backend (checkpoint written).
    """
    if backend is not None and backend not in sweeps.BACKENDS:
        raise ConfigError("backend", backend, f"allowed: {', '.join(sweeps.BACKENDS)}")
    if isinstance(spec, dict):
        spec = sweeps.parse_spec(spec)
    elif not isinstance(spec, sweeps.Spec):
        spec = sweeps.load_spec(spec)
    backend = backend or spec.backend or "local"
    if backend == "ray":
        from qlearn.distributed import ray_runtime, ray_sweep

        ray_sweep.require()
        ray_runtime.check_address(ray_runtime.address_or_env(ray_address))
    for name, value in (("num_cpus_per_trial", num_cpus_per_trial),
                        ("num_gpus_per_trial", num_gpus_per_trial)):
        require(value is None or (is_number(value) and value >= 0), name, value,
                "must be a number >= 0")
    require(max_retries is None or (is_int(max_retries) and max_retries >= 0), "max_retries",
            max_retries, "must be an integer >= 0")
    if spec.search == "optuna":
        ray_options = dict(address=ray_address, num_cpus=spec.num_cpus if num_cpus_per_trial
                           is None else num_cpus_per_trial,
                           num_gpus=spec.num_gpus if num_gpus_per_trial is None
                           else num_gpus_per_trial,
                           max_retries=spec.max_retries if max_retries is None else max_retries)
        return _run_optuna(spec, out, backend, progress, tensorboard, ray_options)
    trials = sweeps.expand(spec)
    configs = {trial.label: _trial_configs(spec, trial.overrides) for trial in trials}
    if backend == "vmap" and (problem := sweep_vmap.loop_problem(configs)):
        raise sweeps.SpecError(spec.source, "backend", "vmap", f"needs every trial on a "
                               f"JAX-native env (loop jax_native); trial {problem[0]!r} "
                               f"{problem[1]}; use backend local or ray")
    out = check_output_path(out)
    with hold_run_folder(out), contextlib.ExitStack() as locks:
        sweeps.check_folder(out, spec, trials)
        write_atomic(out / "sweep.json",
                     json.dumps(sweeps.record(spec, trials), indent=2).encode())
        if backend == "vmap":
            return _run_vmap(spec, trials, configs, out, progress, tensorboard, announce,
                             locks)
        return _run_trials(spec, trials, configs, out, backend, ray_address,
                           num_cpus_per_trial, num_gpus_per_trial, max_retries, progress,
                           tensorboard, _crash_once, locks)


def _trial_configs(spec, overrides: dict):
    """(agent config, train config) of one trial; a bad value is a SpecError naming the
    spec's field."""
    try:
        return make_configs(config_class(spec.algo)(),
                            **sweeps.options(spec, sweeps.Trial(0, overrides, "", "")))
    except ConfigError as error:
        section = "space" if error.field in overrides else "base"
        field = error.field if error.field in ("env", "num_seeds") else \
            f"{section}.{error.field}"
        raise sweeps.SpecError(spec.source, field, error.value, error.allowed) from None


def _run_optuna(spec, out, backend, progress, tensorboard, ray_options) -> SweepResult:
    """``run_sweep`` of an Optuna search (``qlearn.experiment.sweep_optuna``): its trials
    one after another in this process, or as Ray tasks (``_optuna_on_ray``), each in its
    run folder as a grid's trial."""
    from qlearn.experiment import sweep_optuna

    if backend not in ("local", "ray"):
        raise sweeps.SpecError(spec.source, "backend", backend, "search: optuna asks for its "
                               "trials as others end: backend local or ray")
    sweep_optuna.require_optuna()
    _, first_train = _trial_configs(spec, sweep_optuna.first_values(spec))
    out = check_output_path(out)
    total = spec.num_trials * first_train.total_steps
    bar = ProgressBar(total, value_label="last eval") if progress else None
    steps: dict[str, int] = {}
    folders, rows_of = {}, {}

    def open_trial(item, agent_config, train_config):
        """The trial's folder, and the checkpoint bytes it resumes from; None when it
        ended before the study was told (its result read back)."""
        run_dir = out / "runs" / item.folder
        if not unfinished(run_dir):
            return None
        found = newest_intact(reversed(checkpoint_files(run_dir)), intact_bytes)
        folders[item.folder] = TrialFolder(run_dir, agent_config, train_config, tensorboard,
                                            locks)
        rows_of[item.folder] = []
        return found[1] if found else None

    def on_event(name, event):
        folders[name].apply(event)
        if event[0] in ("start", "rows"):
            rows_of[name] = list(event[1]) if event[0] == "start" else \
                rows_of[name] + list(event[1])
            steps[name] = folders[name].step
            if bar is not None and rows_of[name]:
                bar.update(min(sum(steps.values()), total),
                           sweep_optuna.so_far(rows_of[name], "final_return"))

    def train_one(item, agent_config, train_config, report):
        if (data := open_trial(item, agent_config, train_config)) is None and \
                item.folder not in folders:
            return TrainResult(agent_config, train_config,
                               read_metrics(out / "runs" / item.folder), None, None)

        def emit(event):
            on_event(item.folder, event)
            if event[0] == "rows":
                report(rows_of[item.folder])

        try:
            result = run_trial(agent_config, train_config, data, emit)
        except TrainingDiverged as error:
            return str(error)
        finally:
            folders[item.folder].close()
        folders.pop(item.folder).finish(result)
        return result

    with hold_run_folder(out), contextlib.ExitStack() as locks:
        sweeps.check_folder(out, spec, [])
        write_atomic(out / "sweep.json", json.dumps(sweeps.record(spec, []), indent=2).encode())
        with bar or contextlib.nullcontext():
            if backend == "ray":
                search = sweep_optuna.Search(spec, out, first_train.total_steps)
                _optuna_on_ray(spec, search, open_trial, on_event, folders, rows_of,
                               ray_options)
                trials, runs, failed, pruned = search.results()
            else:
                trials, runs, failed, pruned = sweep_optuna.run(
                    spec, out, lambda overrides: _trial_configs(spec, overrides), train_one,
                    first_train.total_steps)
        table = write_results(out, spec, trials, runs, frozenset(pruned))[0] \
            if runs else []
    return SweepResult(table, runs, failed, out, {})


def _optuna_on_ray(spec, search, open_trial, on_event, folders, rows_of, ray_options):
    """An Optuna search's trials as Ray tasks, as many at once as the cluster's CPUs
    allow; each evaluation goes to the pruner on this process, and the trial waits for
    its verdict (``ray_sweep.run``'s ``judge``)."""
    from qlearn.distributed import ray_sweep

    items = {}

    def more(free):
        jobs = []
        while len(jobs) < free and (found := search.next()) is not None:
            item, overrides = found
            agent_config, train_config = _trial_configs(spec, overrides)
            data = open_trial(item, agent_config, train_config)
            if item.folder not in folders:  # ended before the study was told
                search.finish(item, TrainResult(agent_config, train_config, read_metrics(
                    search.out / "runs" / item.folder), None, None))
                continue
            items[item.folder] = item
            jobs.append((item.folder, agent_config, train_config, data))
        return jobs

    def judge(name, event):
        rows = rows_of[name]
        return f"pruned by Optuna at step {int(rows[-1]['step'])}" \
            if search.report(items[name], rows) else ""

    def on_done(name, outcome):
        folder = folders.pop(name)
        folder.close() if isinstance(outcome, str) else folder.finish(outcome)
        search.finish(items[name], outcome)

    try:
        ray_sweep.run([], run_trial, on_event, on_done, setup=worker_setup(), more=more,
                      judge=judge, **ray_options)
    finally:
        for folder in folders.values():
            folder.close()


def _run_trials(spec, trials, configs, out, backend, ray_address, num_cpus_per_trial,
                num_gpus_per_trial, max_retries, progress, tensorboard, _crash_once,
                locks) -> SweepResult:
    """``run_sweep`` once the sweep folder is checked and held."""
    if backend == "ray":
        from qlearn.distributed import ray_sweep

    runs, failed, folders, jobs, steps, starts = {}, {}, {}, [], {}, {}
    labels = {t.folder: t.label for t in trials}
    for trial in trials:
        agent_config, train_config = configs[trial.label]
        run_dir = out / "runs" / trial.folder
        steps[trial.folder] = 0
        if not unfinished(run_dir):
            runs[trial.label] = read_metrics(run_dir)
            steps[trial.folder] = train_config.total_steps
            continue
        found = newest_intact(reversed(checkpoint_files(run_dir)), intact_bytes)
        data = found[1] if found else None
        folders[trial.folder] = TrialFolder(run_dir, agent_config, train_config, tensorboard,
                                             locks)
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
                    crash_once=_crash_once, setup=worker_setup())
            else:
                _run_local(jobs, on_event, on_done)
    finally:
        for folder in folders.values():
            folder.close()
    table = write_results(out, spec, trials, runs)[0] if runs else []
    return SweepResult(table, runs, failed, out, starts)


def _run_vmap(spec, trials, configs, out, progress, tensorboard, announce,
              locks) -> SweepResult:
    """``run_sweep`` on the vmap backend, once the sweep folder is checked and held. A
    trial whose own folder holds checkpoints (another backend's, or a split cut short)
    resumes from them on the local backend; the other unfinished trials are grouped."""
    runs, failed, starts, todo, resumed = {}, {}, {}, [], []
    for trial in trials:
        run_dir = out / "runs" / trial.folder
        if not unfinished(run_dir):
            runs[trial.label] = read_metrics(run_dir)
        else:
            (resumed if checkpoint_files(run_dir) else todo).append(trial)
    groups = sweep_vmap.fit_groups(sweep_vmap.plan_groups(todo, configs), configs)
    if announce is not None and groups:
        sizes = ", ".join(str(len(members)) for members, _ in groups)
        announce(f"vmap backend: {len(todo)} trial(s) x {spec.seeds} seed(s) in "
                 f"{len(groups)} compiled program(s) (trials per program: {sizes})"
                 + (f"; {len(runs)} finished trial(s) skipped" if runs else "")
                 + (f"; {len(resumed)} resumed from their own checkpoints one by one"
                    if resumed else ""))
    if resumed:
        part = _run_trials(spec, resumed, configs, out, "local", None, None, None, None,
                           progress, tensorboard, (), locks)
        runs.update(part.runs)
        failed.update(part.failed)
        starts.update(part.starts)

    def on_done(label, outcome):
        (failed if isinstance(outcome, str) else runs)[label] = outcome

    sweep_vmap.run_groups(groups, configs, out, progress, tensorboard,
                          lambda label, step: starts.setdefault(label, []).append(step),
                          on_done)
    table = write_results(out, spec, trials, runs)[0] if runs else []
    return SweepResult(table, runs, failed, out, starts)


def write_results(out: Path, spec, trials: list, runs: dict[str, list[dict]],
                  pruned: frozenset = frozenset()) -> tuple[list[dict], str]:
    """Write table.csv, table.md and the figures for the finished trials.

    ``runs``: trial label -> its metrics rows (trials missing from it are left out);
    ``pruned``: labels of trials an Optuna pruner stopped, marked "(pruned)" in the table.
    Returns (the table, its Markdown text).
    """
    from qlearn.experiment.compare import figure_return_and_q, summarise, write_table
    from qlearn.experiment.plots import learning_curves

    out = Path(out)
    done = [t for t in trials if t.label in runs]
    ordered = {t.label: runs[t.label] for t in done}
    table = summarise(ordered, summaries=("final_return", "auc_return"))
    for entry, trial in zip(table, done):
        if trial.label in pruned:
            entry["configuration"] += " (pruned)"
        entry.update({"folder": f"runs/{trial.folder}"})
        entry.update({name: sweeps.value_text(v) for name, v in trial.overrides.items()})
    text = write_table(table, out, summaries=("final_return", "auc_return"))
    learning_curves(ordered, out / "learning_curves.png",
                    title=f"{spec.name + ': ' if spec.name else ''}sweep on {spec.env}")
    figure_return_and_q(ordered, out / "return_and_q.png",
                        legend_title=f"trials on {spec.env}")
    return table, text
