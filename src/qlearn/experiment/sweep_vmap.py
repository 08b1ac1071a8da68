"""The ``vmap`` backend of a sweep: the trials x seeds of a sweep in as few compiled
programs as their static fields allow (``qlearn.loops.sweep_group``).

Trials are grouped by everything but the float fields of their agent configs (which every
program takes as traced arguments): one group, one program, trained as one run of
``trials x seeds`` seeds by the driver (signals, checkpoints, resume) in a hidden run
folder ``OUT/.vmap/<group>/``. When the group ends it is split into the usual per-trial
run folders ``OUT/runs/<trial>/`` (config.json of the trial, metrics.csv of its seeds,
its final and best parameters and its final checkpoint, all sliced to its seeds), so that
``evaluate``, ``plot``, ``compare``, ``load`` and the sweep's table read them as they read
the per-trial backend's; the group folder is then removed. An interrupted group resumes
from its newest checkpoint, exactly. A group whose state would not fit in memory
(``qlearn.experiment.preflight``) is split into groups that fit; a seed that diverges
fails its trial, and the rest of its group is trained again without it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import shutil
from pathlib import Path
from typing import Callable

import jax

from qlearn.core.hyperparams import float_fields
from qlearn.errors import ResourceError, TrainingDiverged
from qlearn.experiment import checkpoint
from qlearn.experiment.driver import checkpoint_files, drive, hold_run_folder, load_state, \
    newest_intact, write_run_checkpoint
from qlearn.experiment.preflight import MEMORY_FRACTION, memory_limit, state_bytes
from qlearn.experiment.results import TrainResult, is_finished, write_final
from qlearn.experiment.run_folder import RunWriter, folder_config
from qlearn.loops import select
from qlearn.loops.sweep_group import make_group_trainer

GROUPS_FOLDER = ".vmap"
_GIB = 2**30


def loop_problem(configs: dict) -> tuple[str, str] | None:
    """(trial label, why) of the first trial the vmap backend cannot run (it needs the
    jax_native loop), or None."""
    for label, (_, train_config) in configs.items():
        loop = select.loop_name(train_config)
        if loop != "jax_native":
            return label, f"runs on the {loop} loop (env {train_config.env!r})"
    return None


def static_part(agent_config, train_config) -> str:
    """What must be equal for two trials to share a program: every field but the agent
    config's floats."""
    floats = {name: 0.0 for name in float_fields(type(agent_config))}
    return repr((dataclasses.replace(agent_config, **floats), train_config))


def plan_groups(trials, configs) -> list[list]:
    """The trials grouped by ``static_part``, in order of their first trial."""
    groups: dict[str, list] = {}
    for trial in trials:
        groups.setdefault(static_part(*configs[trial.label]), []).append(trial)
    return list(groups.values())


def fit_groups(groups, configs, limit=None) -> list[tuple[list, object]]:
    """``groups`` split where a group's state would not fit in memory
    (``preflight.MEMORY_FRACTION`` of ``limit``, default ``preflight.memory_limit()``),
    each with its built trainer (None for the parts of a split group); ResourceError in
    one line when even one trial does not fit. Nothing is compiled (shapes only)."""
    limit_bytes, what = memory_limit() if limit is None else limit
    fitted = []
    for members in groups:
        trainer = _trainer(members, configs)
        per_trial = sum(state_bytes(trainer).values()) / len(members)
        largest = int(MEMORY_FRACTION * limit_bytes // per_trial) if per_trial else len(members)
        if largest < 1:
            raise ResourceError(
                f"one trial of the vmap sweep ({members[0].label}) needs about "
                f"{per_trial / _GIB:.3g} GiB but this machine's {what} is "
                f"{limit_bytes / _GIB:.3g} GiB; lower buffer_size, hidden_sizes or seeds")
        if largest >= len(members):
            fitted.append((members, trainer))
        else:
            fitted += [(members[i:i + largest], None)
                       for i in range(0, len(members), largest)]
    return fitted


def _trainer(members, configs):
    agent_configs = [configs[t.label][0] for t in members]
    return make_group_trainer(agent_configs, configs[members[0].label][1])


def group_folder(out: Path, members) -> Path:
    """The hidden run folder of a group (named by its trials)."""
    digest = hashlib.sha256("\n".join(t.folder for t in members).encode()).hexdigest()[:12]
    return Path(out) / GROUPS_FOLDER / f"{members[0].index:03d}+{len(members)}-{digest}"


def run_groups(groups, configs, out: Path, progress: bool, tensorboard: bool,
               on_start: Callable[[str, int], None], on_done: Callable) -> None:
    """Train every group of ``fit_groups``, then split it into its trials' run folders.

    ``on_start(label, step)``: a trial starts at env step ``step``; ``on_done(label,
    outcome)``: its rows (a list), or why it failed (a str). A seed that diverges fails
    its trial; the others of its group are trained again without it.
    """
    for members, trainer in groups:
        members = list(members)
        while members:
            trainer = trainer or _trainer(members, configs)
            folder = group_folder(out, members)
            try:
                step = _train_group(trainer, folder, progress)
                for label in (t.label for t in members):
                    on_start(label, step)
                for trial, rows in zip(members, split_group(trainer, folder, members,
                                                            configs, out, tensorboard)):
                    on_done(trial.label, rows)
                members = []
            except TrainingDiverged as error:
                trial = members[error.seed // trainer.seeds_per_trial]
                fields = dataclasses.asdict(configs[trial.label][0])  # the trial's values
                on_done(trial.label, str(TrainingDiverged(
                    error.step, error.quantity, error.seed % trainer.seeds_per_trial, None,
                    {name: fields[name] for name in error.settings if name in fields})))
                members.remove(trial)
            finally:
                trainer.close()
                trainer = None
            shutil.rmtree(folder, ignore_errors=True)
    if (Path(out) / GROUPS_FOLDER).exists() and not any((Path(out) / GROUPS_FOLDER).iterdir()):
        (Path(out) / GROUPS_FOLDER).rmdir()


def _train_group(trainer, folder: Path, progress: bool) -> int:
    """Train (or resume, or find finished) the group run in ``folder``; returns the env
    step it started from in this call."""
    if is_finished(folder):
        return trainer.final_step
    found = checkpoint_files(folder) if folder.exists() else []
    loaded = newest_intact(reversed(found), lambda path: load_state(
        trainer, path, f"remove {folder} to train the group again")) if found else None
    if loaded is None:
        drive(trainer, folder, progress, tensorboard=False)
        return 0
    path, (state, header) = loaded
    drive(trainer, folder, progress, tensorboard=False, state=state, rows=header["rows"],
          wall_offset=header["wall_s"], resuming=True, resumed_from=path)
    return int(header["step"])


def split_group(trainer, folder: Path, members, configs, out: Path,
                tensorboard: bool) -> list[list[dict]]:
    """Write each trial's run folder from the group's final checkpoint; returns the
    trials' metrics rows (seeds numbered from 0 in each)."""
    path = checkpoint_files(folder)[-1]
    state, header = checkpoint.load(path, trainer.state_template())
    state = jax.device_get(state)
    all_rows = []
    for position, trial in enumerate(members):
        agent_config, train_config = configs[trial.label]
        seeds = trainer.trial_seeds(position)
        rows = [dict(row, seed=row["seed"] - seeds.start) for row in header["rows"]
                if seeds.start <= row["seed"] < seeds.stop]
        part = jax.tree.map(lambda x, seeds=seeds: x[seeds], state)
        config = folder_config(agent_config, train_config)
        run_dir = Path(out) / "runs" / trial.folder
        if run_dir.exists():  # a split cut short, or another backend's unfinished start
            shutil.rmtree(run_dir)
        with hold_run_folder(run_dir):
            writer = RunWriter(run_dir, config, tensorboard)
            try:
                writer.append(rows)
            finally:
                writer.close()
            trial_header = {"kind": "run", "config": config, "step": header["step"],
                            "rows": rows, "wall_s": header["wall_s"]}
            write_run_checkpoint(run_dir, int(header["step"]),
                                 checkpoint.dumps(part, trial_header),
                                 train_config.keep_checkpoints)
            write_final(run_dir, TrainResult(agent_config, train_config, rows,
                                             part.agent.params, part.book.best_params,
                                             run_dir))
        all_rows.append(rows)
    return all_rows
