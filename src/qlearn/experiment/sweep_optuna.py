"""An Optuna search (``search: optuna`` in a sweep spec): Optuna's seeded TPE sampler
asks for one configuration at a time from the spec's lists (categorical) and ranges
(``{low, high, log}``), each trial trains in its own run folder as a sweep trial does,
and a pruner (median by default, or hyperband, or none) is told the objective after
every periodic greedy evaluation; a pruned trial ends cleanly at that evaluation
(``qlearn.StopTraining``), with its final files, and is marked in the table. Locally the
trials run one after another; on Ray (``qlearn.experiment.sweep_run``) as many at once as
the cluster holds, against the same study (``Search``).

The study lives in ``OUT/study.db`` (SQLite): running the same search into the same
folder again continues it: a trial that was interrupted resumes from its newest
checkpoint under its own trial number, and new trials are asked for until
``num_trials`` have ended. Optuna is an optional extra: ``pip install 'qlearn[optuna]'``.

The objective is the IQM over seeds of the final greedy return, or of the area under
the curve (``objective: auc_return``); the pruner sees the mean over seeds of the same
quantity so far.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qlearn.errors import ConfigError, StopTraining

STUDY = "study.db"


def require_optuna():
    """The optuna module, or a one-line ConfigError naming the extra."""
    try:
        import optuna
    except ImportError:
        raise ConfigError("search", "optuna", "needs Optuna: pip install 'qlearn[optuna]'") \
            from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def first_values(spec) -> dict:
    """One value of every searched field (a list's first, a range's low): the trial
    that the spec is validated with before anything is asked or trained."""
    return {name: values[0] if isinstance(values, list) else
            (int(values["low"]) if values["integer"] else values["low"])
            for name, values in spec.space.items()}


def _suggest(trial, spec) -> dict:
    values = {}
    for name, space in spec.space.items():
        if isinstance(space, list):
            # Optuna's categorical choices must be plain scalars: a tuple (layer sizes)
            # is chosen by its index
            index = trial.suggest_categorical(name, list(range(len(space)))) \
                if any(isinstance(v, tuple) for v in space) else None
            values[name] = space[index] if index is not None else \
                trial.suggest_categorical(name, space)
        elif space["integer"]:
            values[name] = trial.suggest_int(name, int(space["low"]), int(space["high"]),
                                             log=space["log"])
        else:
            values[name] = trial.suggest_float(name, space["low"], space["high"],
                                               log=space["log"])
    return values


def _values(frozen, spec) -> dict:
    """The configuration of a trial already in the study."""
    values = {}
    for name, space in spec.space.items():
        value = frozen.params[name]
        if isinstance(space, list) and any(isinstance(v, tuple) for v in space):
            value = space[value]
        values[name] = value
    return values


def _pruner(optuna, spec, total_steps: int):
    name = spec.optuna["pruner"]
    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=0)
    if name == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=1, max_resource=total_steps)
    return optuna.pruners.NopPruner()


def so_far(rows: list[dict], objective: str) -> float:
    """What the pruner is told: the mean over seeds of the last evaluation's return
    (final_return) or of the mean of all evaluations so far (auc_return)."""
    steps = sorted({r["step"] for r in rows})
    means = [np.nanmean([r["eval_return_mean"] for r in rows if r["step"] == s])
             for s in steps]
    return float(means[-1] if objective == "final_return" else np.mean(means))


class Search:
    """The study of a search and its trials, asked for one at a time (``next``), told
    each evaluation (``report``: whether to prune) and each end (``finish``); several
    may run at once (``qlearn sweep --backend ray``).

    Args:
      spec: the validated spec (``search: optuna``).
      out: the sweep folder (held by the caller).
      total_steps: env steps of a trial (the hyperband pruner's largest resource).
    """

    def __init__(self, spec, out: Path, total_steps: int):
        from qlearn.experiment import sweep as sweeps

        self.optuna = optuna = require_optuna()
        self.spec, self.out, self._make = spec, Path(out), sweeps.make_trial
        self.study = optuna.create_study(
            study_name="qlearn-sweep", storage=f"sqlite:///{self.out / STUDY}",
            load_if_exists=True, direction=spec.optuna["direction"],
            sampler=optuna.samplers.TPESampler(seed=spec.seed),
            pruner=_pruner(optuna, spec, total_steps))
        self._seen: set = set()
        # every trial's label and folder, made in trial order (as a grid's are): a label
        # made unique by its number stays the same in every later call
        self.items = {t.number: self._make(t.number, _values(t, spec), self._seen)
                      for t in self.study.trials if set(spec.space) <= set(t.params)}
        self.active: dict = {}  # label -> the Optuna trial of a trial being trained
        self.trials, self.runs, self.failed, self.pruned = [], {}, {}, set()

    def next(self):
        """(the next trial's item, its overrides), or None once enough are asked for: an
        earlier call's interrupted trial first (its folder resumes from its
        checkpoint), then new ones until ``num_trials`` have ended or are running."""
        state = self.optuna.trial.TrialState
        running = {t.number for t in self.active.values()}
        while True:
            trials = self.study.trials
            stale = [t for t in trials if t.state == state.RUNNING and t.number not in running]
            if stale and stale[0].number not in self.items:  # stopped before its values
                self.study.tell(stale[0].number, state=state.FAIL)
                continue
            break
        if stale:
            trial = self.optuna.trial.Trial(self.study, stale[0]._trial_id)
            overrides = _values(stale[0], self.spec)
        elif sum(t.state.is_finished() for t in trials) + len(running) >= self.spec.num_trials:
            return None
        else:
            trial = self.study.ask()
            overrides = _suggest(trial, self.spec)
            self.items[trial.number] = self._make(trial.number, overrides, self._seen)
        item = self.items[trial.number]
        self.active[item.label] = trial
        return item, overrides

    def report(self, item, rows: list[dict]) -> bool:
        """Tell the pruner a trial's objective so far (its rows); whether it is pruned."""
        trial = self.active[item.label]
        trial.report(so_far(rows, self.spec.optuna["objective"]), int(rows[-1]["step"]))
        if trial.should_prune():
            self.pruned.add(item.label)
            return True
        return False

    def finish(self, item, outcome) -> None:
        """Tell the study how a trial ended: its TrainResult, or why it failed."""
        from qlearn.experiment.compare import summarise

        trial, state = self.active.pop(item.label), self.optuna.trial.TrialState
        if isinstance(outcome, str):
            self.failed[item.label] = outcome
            self.study.tell(trial, state=state.FAIL)
            return
        self.runs[item.label] = outcome.metrics
        if item.label in self.pruned:
            self.study.tell(trial, state=state.PRUNED)
        else:
            objective = self.spec.optuna["objective"]
            entry = summarise({item.label: outcome.metrics}, summaries=(objective,))[0]
            self.study.tell(trial, float(entry[f"{objective}_iqm"]))
        self.trials.append(item)

    def results(self) -> tuple:
        """(trials, runs, failed, pruned): the ended trials in order (an earlier call's
        too), label -> metrics rows, label -> why it failed, the pruned trials' labels."""
        _previous(self.study, self.out, self.items, self.trials, self.runs, self.pruned)
        return self.trials, self.runs, self.failed, self.pruned


def run(spec, out: Path, configs_of, train_one, total_steps: int) -> tuple:
    """Ask, train and tell, one trial after another, until ``spec.num_trials`` trials
    have ended (``Search``).

    Args:
      configs_of: overrides -> (agent config, train config), a SpecError if bad.
      train_one: (trial, agent config, train config, report) -> TrainResult, or a string
        (why it failed); ``report(rows)`` is called after every evaluation and raises
        StopTraining when the pruner says so.
    Returns:
      ``Search.results``.
    """
    search = Search(spec, out, total_steps)
    while (found := search.next()) is not None:
        item, overrides = found
        agent_config, train_config = configs_of(overrides)

        def report(rows, item=item):
            if search.report(item, rows):
                raise StopTraining(f"pruned by Optuna at step {int(rows[-1]['step'])}")

        search.finish(item, train_one(item, agent_config, train_config, report))
    return search.results()


def _previous(study, out, items, trials, runs, pruned) -> None:
    """The trials an earlier call ended (read from their folders), in trial order."""
    from qlearn.experiment.run_folder import read_metrics
    from qlearn.experiment.results import unfinished

    done = {t.index for t in trials}
    for frozen in study.trials:
        if frozen.number in done or frozen.state.name not in ("COMPLETE", "PRUNED"):
            continue
        item = items[frozen.number]
        run_dir = Path(out) / "runs" / item.folder
        if unfinished(run_dir):
            continue
        runs[item.label] = read_metrics(run_dir)
        if frozen.state.name == "PRUNED":
            pruned.add(item.label)
        trials.append(item)
    trials.sort(key=lambda t: t.index)
