"""A grid of runs (``run_compare``, behind ``qlearn.api.compare``) and its summaries: the
comparison table and the figures.

Per configuration, over seeds (interquartile mean and 95% percentile-bootstrap interval):
final eval return (the last evaluation), area under the curve (the mean of the eval
return over all evaluations, i.e. the area divided by the run length) and over-estimation
bias (estimated Q minus true discounted return, over all counted states and at the start
state, averaged over all evaluations of the run).
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from qlearn.agents.dqn import DQNConfig
from qlearn.agents.registry import algo_name
from qlearn.diagnostics.statistics import bootstrap_interval, iqm
from qlearn.errors import ConfigError, RunFolderError
from qlearn.experiment.configs import comparable, make_configs
from qlearn.experiment.driver import drive, resume
from qlearn.experiment.plots import column_label, curve, steps_axis
from qlearn.experiment.results import unfinished
from qlearn.experiment.run_folder import LOCK_NAME, check_output_path, config_dict, hold, \
    read_config, read_metrics, write_atomic
from qlearn.loops import select

def value_label(value, float_digits: int | None = None) -> str:
    """A config value as a configuration's name shows it: booleans lower-case, layer
    sizes joined by commas, floats with ``float_digits`` significant digits (None: as
    ``str``; a sweep's random draws use 4)."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    if isinstance(value, float) and float_digits is not None:
        return f"{value:.{float_digits}g}"
    return str(value)


SUMMARY = (("final_return", "eval_return_mean", "last"),
           ("auc_return", "eval_return_mean", "mean"),
           ("overestimation", "overestimation", "mean"),
           ("start_overestimation", "start_overestimation", "mean"))


def per_seed(rows: list[dict], column: str, how: str) -> np.ndarray:
    """One number per seed: the last or the mean value of ``column`` over evaluations."""
    _, values = curve(rows, column)
    if how == "last":
        return values[:, -1]
    return np.nanmean(values, axis=1)


def _chosen(summaries) -> tuple:
    return SUMMARY if summaries is None else tuple(s for s in SUMMARY if s[0] in summaries)


def summarise(runs: dict[str, list[dict]], summaries=None) -> list[dict]:
    """The table: one dict per configuration with IQM and interval of every summary
    (or of those named in ``summaries``, e.g. ("final_return", "auc_return"))."""
    table = []
    for label, rows in runs.items():
        entry = {"configuration": label, "seeds": len({r["seed"] for r in rows})}
        for name, column, how in _chosen(summaries):
            values = per_seed(rows, column, how)
            values = values[~np.isnan(values)]
            low, high = bootstrap_interval(values)
            entry.update({f"{name}_iqm": iqm(values), f"{name}_low": low,
                          f"{name}_high": high})
        table.append(entry)
    return table


def write_table(table: list[dict], folder: Path, summaries=None) -> str:
    """Write table.csv and table.md into ``folder`` (the columns of ``summaries``, default
    all); returns the Markdown text."""
    with open(folder / "table.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    header = ["configuration", "seeds"] + [name for name, _, _ in _chosen(summaries)]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for entry in table:
        cells = [entry["configuration"], str(entry["seeds"])]
        for name, _, _ in _chosen(summaries):
            m, lo, hi = (entry[f"{name}_{k}"] for k in ("iqm", "low", "high"))
            cells.append("n/a" if math.isnan(m) else f"{m:.3g} [{lo:.3g}, {hi:.3g}]")
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n\nIQM over seeds [95% bootstrap interval]\n"
    (folder / "table.md").write_text(text)
    return text


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_return_and_q(runs: dict[str, list[dict]], out: Path,
                        legend_title: str | None = None) -> Path:
    """Mnih et al. (2013) Figure 4 style: eval return and mean max-Q on held-out states over
    training, two panels, one line (mean over seeds, min-max band) per configuration.
    ``legend_title`` says what was compared; the seed count is added to it."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    seed_counts = set()
    for ax, column, title in ((axes[0], "eval_return_mean", "average greedy return"),
                              (axes[1], "avg_max_q", "average max-Q on held-out states")):
        for label, rows in runs.items():
            steps, values = curve(rows, column)
            seed_counts.add(values.shape[0])
            line, = ax.plot(steps, np.nanmean(values, axis=0), label=label)
            ax.fill_between(steps, np.nanmin(values, axis=0), np.nanmax(values, axis=0),
                            color=line.get_color(), alpha=0.15, linewidth=0)
        ax.set_title(title)
        ax.set_ylabel(column_label(column))
        steps_axis(ax)
        ax.grid(alpha=0.3)
    seeds = "/".join(str(n) for n in sorted(seed_counts))
    band = f"line: mean over {seeds} seeds; band: min to max"
    axes[0].legend(fontsize=8, title_fontsize=8,
                   title=f"{legend_title}\n{band}" if legend_title else band)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def figure_estimate_vs_truth(runs: dict[str, list[dict]], out: Path,
                             start_state: bool = False) -> Path:
    """van Hasselt et al. (2016) Figure 5 style: the value estimate (solid) and the true
    discounted return of the greedy policy (dashed) over training, one colour per
    configuration, means over seeds."""
    plt = _pyplot()
    estimate, truth = ("start_q", "start_return") if start_state else ("q_estimate",
                                                                       "true_return")
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for label, rows in runs.items():
        steps, q = curve(rows, estimate)
        _, g = curve(rows, truth)
        line, = ax.plot(steps, np.nanmean(q, axis=0), label=f"{label}: estimate")
        ax.plot(steps, np.nanmean(g, axis=0), linestyle="--", color=line.get_color(),
                label=f"{label}: true return")
    steps_axis(ax)
    ax.set_ylabel("value at the start state (discounted)" if start_state
                  else "value over visited states (discounted)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def check_grid(grid: dict[str, list]) -> None:
    """Refuse (ConfigError) a grid whose alternatives would train a configuration twice:
    a field with no values or with a value listed more than once."""
    for name, values in grid.items():
        values = list(values)
        if not values:
            raise ConfigError(name, values, "needs at least one value")
        seen = []
        for value in values:
            if value in seen:
                raise ConfigError(name, value, "is listed more than once; give each "
                                  "alternative once")
            seen.append(value)


def compare_record(grid: dict[str, list], config, env: str, seeds: int,
                   train_options: dict) -> dict:
    """What compare.json holds: the grid, the base options, the env and the seed count
    (a re-run into the same folder must give the same)."""
    return json.loads(json.dumps({
        "env": env, "seeds": seeds, "grid": grid,
        "base": {"algo": algo_name(config), "agent": dataclasses.asdict(config),
                 "options": train_options}}, default=str))


def _differences(found, expected, prefix: str = "") -> list[str]:
    """The keys (dotted, e.g. ``grid.double_q``, ``base.agent.learning_rate``) whose
    values differ between two records."""
    if not (isinstance(found, dict) and isinstance(expected, dict)) or prefix.count(".") > 2:
        return [prefix.rstrip(".") or "compare.json"] if found != expected else []
    return [name for key in sorted(set(found) | set(expected), key=str)
            for name in _differences(found.get(key), expected.get(key), f"{prefix}{key}.")]


def check_folder(out: Path, record: dict) -> None:
    """Refuse (ConfigError on ``out``) a folder that holds another comparison (naming
    what differs) or something else; one that holds this comparison is continued."""
    path = out / "compare.json"
    if not path.exists():
        if out.exists() and any(p.name != LOCK_NAME for p in out.iterdir()):
            raise ConfigError("out", str(out), "is not empty and holds no comparison (no "
                              "compare.json); choose another folder")
        return
    try:
        found = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ConfigError("out", str(out), "has a corrupt compare.json; choose another "
                          "folder") from None
    differ = _differences(found, record)
    if differ:
        raise ConfigError("out", str(out), f"holds another comparison (this command differs "
                          f"in {', '.join(differ)}); choose another folder, or run the "
                          f"command that made it")


def _run_one(agent_config, train_config, run_dir: Path, progress: bool, on_chunk):
    """One configuration of a comparison: its metrics rows, kept from a finished run,
    continued from its newest checkpoint (``driver.resume``), or trained afresh."""
    if not unfinished(run_dir):
        return read_metrics(run_dir)
    if (run_dir / "config.json").exists():
        found = comparable(read_config(run_dir))
        expected = comparable(config_dict(algo_name(agent_config), agent_config,
                                          train_config))
        if any(found.get(k) != expected.get(k) for k in ("algo", "agent", "train")):
            raise RunFolderError(f"{run_dir}: config.json is not this comparison's "
                                 f"configuration; choose another folder")
        return resume(run_dir, progress, True, on_chunk).metrics
    trainer = select.make_trainer(agent_config, train_config)
    try:
        return drive(trainer, run_dir, progress, True, on_chunk).metrics
    finally:
        trainer.close()


def run_compare(grid: dict[str, list], config=None, *, env: str = "CartPole-v1",
                seeds: int = 5, out: str | Path, progress: bool = False,
                on_chunk: Callable[[str, list[dict]], None] | None = None,
                **train_options) -> list[dict]:
    """Train every combination of ``grid`` x ``seeds`` and summarise them in one folder.

    Each configuration is one run (its seeds vmapped in one program) in
    ``out/runs/<name>/`` with over-estimation diagnostics on. ``out`` gets table.csv and
    table.md (IQM and 95% bootstrap interval over seeds of final return, area under the
    curve and mean over-estimation bias), return_and_q.png (Mnih et al. 2013, Figure 4 style),
    estimate_vs_truth.png and start_estimate_vs_truth.png (van Hasselt et al. 2016,
    Figure 5 style). Every configuration is validated before any is trained (a value
    listed twice in one field's alternatives is refused). ``out`` records the comparison
    in compare.json: running the same comparison into the same folder again keeps the
    finished runs, resumes an interrupted one exactly from its newest checkpoint and
    starts those never started; another comparison there is refused, naming what differs.

    Args:
      grid: field name (of DQNConfig or TrainConfig) -> list of values; the
        configurations are named by the fields with more than one value.
      config: the base agent config (a ``DQNConfig``; None: the defaults).
      env: environment id, as in ``train``.
      seeds: seeds per configuration, vmapped in one program.
      out: the comparison's folder (required).
      progress: show a progress bar on stderr.
      on_chunk: called with a configuration's name and its new metrics rows after every
        evaluation.
      **train_options: fixed TrainConfig options (total_steps, eval_period, ...).

    Returns:
      list[dict]: the table, one dict per configuration (its name under
        "configuration", then the IQMs and intervals of table.csv).

    Raises:
      ConfigError: a bad grid (an empty list, a value listed twice, an unknown field), a
        bad option, or an ``out`` that is not empty and holds another comparison or none.
      RunFolderError: a run folder in ``out`` that belongs to another configuration.
      TrainingInterrupted: SIGINT/SIGTERM arrived (the run in progress wrote a
        checkpoint; running the same comparison again resumes it).
    """
    config = DQNConfig() if config is None else config
    agent_names = {f.name for f in dataclasses.fields(config)}
    check_grid(grid)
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
    out = check_output_path(out)
    record = compare_record(grid, config, env, seeds, train_options)
    runs = {}
    with hold(out):
        check_folder(out, record)
        write_atomic(out / "compare.json", json.dumps(record, indent=2).encode())
        for label, agent_config, train_config in plans:
            name = "".join(c if c.isalnum() or c in "._" else "-" for c in label)
            chunk = None if on_chunk is None else \
                (lambda rows, label=label: on_chunk(label, rows))
            runs[label] = _run_one(agent_config, train_config, out / "runs" / name,
                                   progress, chunk)
    table = summarise(runs)
    write_table(table, out)
    varied = [k for k in grid if len(grid[k]) > 1]
    figure_return_and_q(runs, out / "return_and_q.png",
                        legend_title=f"{env}: {', '.join(varied) or 'one configuration'}")
    figure_estimate_vs_truth(runs, out / "estimate_vs_truth.png")
    figure_estimate_vs_truth(runs, out / "start_estimate_vs_truth.png", start_state=True)
    return table
