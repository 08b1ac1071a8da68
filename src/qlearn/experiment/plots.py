"""Figures of learning curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def curve(rows: list[dict], column: str):
    """steps [n] and values [num_seeds, n] from metrics rows."""
    seeds = sorted({int(r["seed"]) for r in rows})
    per_seed = [[r for r in rows if int(r["seed"]) == s] for s in seeds]
    n = min(len(p) for p in per_seed)
    steps = np.array([r["step"] for r in per_seed[0][:n]])
    values = np.array([[r[column] for r in p[:n]] for p in per_seed], dtype=float)
    return steps, values


# What each metrics.csv column is, with its unit, for axis labels.
COLUMN_LABELS = {
    "eval_return_mean": "greedy return per episode (undiscounted)",
    "eval_return_std": "std of the greedy return over episodes",
    "avg_max_q": "mean max_a Q(s, a) on held-out states",
    "train_episode_return": "training episode return (undiscounted, exploring)",
    "loss": "TD loss (mean over gradient steps)",
    "epsilon": "exploration epsilon",
    "wall_s": "wall time since process start (s)",
    "q_estimate": "Q(s_t, a_t) over visited states",
    "true_return": "discounted return received from s_t",
    "overestimation": "Q(s_t, a_t) - discounted return",
}


def column_label(column: str) -> str:
    """An axis label for a metrics column: what it is and its unit."""
    return COLUMN_LABELS.get(column, column.replace("_", " "))


def steps_axis(ax) -> None:
    """Label the x axis as environment steps, with ticks like 100k and 1.5M."""
    from matplotlib.ticker import EngFormatter

    ax.set_xlabel("environment steps")
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))


# The figure file types a path may end with (what matplotlib's Agg backend writes).
FIGURE_TYPES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff",
                ".webp")


def check_figure_path(path) -> Path:
    """``path`` as a Path a figure can be written to, or a one-line ConfigError ("out")."""
    from qlearn.errors import ConfigError
    from qlearn.experiment.run_folder import check_output_path

    path = check_output_path(path)
    if path.suffix.lower() not in FIGURE_TYPES:
        raise ConfigError("out", str(path), f"allowed file types: {', '.join(FIGURE_TYPES)}")
    if path.is_dir():
        raise ConfigError("out", str(path), "is a folder; name a figure file")
    return path


def learning_curves(runs: dict[str, list[dict]], out: Path, column: str = "eval_return_mean",
                    title: str | None = None) -> Path:
    """One line per run: the mean over seeds of ``column`` against env steps, with a
    min-max band over seeds. ``runs`` maps a label to its metrics rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    banded = False
    for label, rows in runs.items():
        steps, values = curve(rows, column)
        if values.size == 0:
            continue
        mean = np.nanmean(values, axis=0)
        seeds = values.shape[0]
        line, = ax.plot(steps, mean,
                        label=f"{label} (mean of {seeds} seed{'s' if seeds > 1 else ''})")
        if values.shape[0] > 1:
            banded = True
            ax.fill_between(steps, np.nanmin(values, axis=0), np.nanmax(values, axis=0),
                            color=line.get_color(), alpha=0.2, linewidth=0)
    steps_axis(ax)
    ax.set_ylabel(column_label(column))
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title="line: mean over seeds; band: min to max" if banded else None,
              title_fontsize=7)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out)
    plt.close(fig)
    return out
