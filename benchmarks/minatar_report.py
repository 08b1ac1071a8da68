"""The MinAtar suite's results page from its result files (``minatar_suite.py --report``).

Per game: a table (algorithm, IQM of the seeds' final returns with its 95% percentile
bootstrap interval, seeds, wall seconds, the settings that differ between presets) and a
figure of the evaluation curves (mean over seeds, min-max band). Over games: each run's
final return divided by the reference algorithm's IQM final on that game (DQN), pooled
over games and seeds, its IQM and bootstrap interval (Agarwal et al. 2021; the interval
here resamples the pooled runs, not seeds within each game). Imports no JAX.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from qlearn.diagnostics.statistics import bootstrap_interval, iqm

WALL_SECONDS = (
    "Wall seconds are one job's process, imports and compiling included, summed over "
    "resumes, on the CPUs listed for it under Machines and commands (a job run beside "
    "others with `--workers` had its own share of them). The jobs ran over many "
    "sittings, not all on one host: wall seconds are comparable between rows with the "
    "same platform, CPU and share of CPUs there.")

SUITE_INTRO = (
    "Five MinAtar games (gymnax ids) x algorithms, each at its preset's settings "
    "(sticky actions and evaluation epsilon as the preset has them, shown per row), "
    "seeds vmapped in one program, 20 greedy evaluations per run (every 50k env "
    "steps of the suite's 1M); the final return of a seed is the mean return of its "
    "last evaluation. IQM and its 95% percentile-bootstrap interval are over seeds "
    f"(`qlearn.diagnostics.statistics`). {WALL_SECONDS} Reproduce with "
    "`python benchmarks/minatar_suite.py` (the jobs without a result file), then "
    "`python benchmarks/minatar_suite.py --report`. The purejaxql rows are their "
    "`pqn_minatar.py` with its own MinAtar config (the one qlearn's `pqn-minatar` "
    "preset copies), 3 vmapped seeds at the same budget, run unmodified by "
    "`python benchmarks/pqn_minatar.py --suite`. Their final return is the greedy "
    "return (32 episodes) of each seed's saved parameters, evaluated as qlearn's "
    "are; their curve (dashed) is their script's own test during training, read "
    "from its W&B offline log: the mean return of the episodes that 128 greedy envs "
    "end within the game's step limit, which counts short episodes more often than "
    "long ones, so it is not the same measure as the final point. A row's commit is "
    "the code that ran: qlearn's for qlearn's rows, purejaxql's for theirs.")


def read_result(path: Path) -> dict:
    """A result file: {"header": {...}, "seeds": [{"seed", "curve", "final_return"}]}."""
    lines = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    if not lines or lines[0].get("kind") != "header":
        raise ValueError(f"{path}: not a MinAtar suite result file (no header line)")
    return {"header": lines[0], "seeds": [line for line in lines[1:]
                                          if line.get("kind") == "seed"]}


def entry(result: dict) -> dict:
    """One algorithm on one game: its finals, their IQM and interval, and its header."""
    finals = [s["final_return"] for s in result["seeds"] if s["final_return"] is not None]
    low, high = bootstrap_interval(finals)
    return {"finals": finals, "iqm": iqm(finals), "interval": (low, high),
            "num_seeds": len(finals), "wall_s": result["header"].get("wall_s"),
            "header": result["header"], "curves": [s["curve"] for s in result["seeds"]]}


def summarise(results_dir: Path, games, algos, reference: str = "dqn") -> dict:
    """{"games": {game: {algo: entry}}, "missing": [job, ...], "aggregate": {algo:
    {"iqm", "interval", "num_runs", "games"}}, "reference": reference}."""
    per_game, missing = {}, []
    for game in games:
        per_game[game] = {}
        for algo in algos:
            path = Path(results_dir) / f"{game}__{algo}.jsonl"
            if path.exists():
                per_game[game][algo] = entry(read_result(path))
            else:
                missing.append(f"{game}__{algo}")
    aggregate = {}
    for algo in algos:
        values, used = [], []
        for game, found in per_game.items():
            ref = found.get(reference)
            if algo not in found or ref is None or not ref["iqm"] > 0:
                continue
            values.extend(np.asarray(found[algo]["finals"], float) / ref["iqm"])
            used.append(game)
        if values:
            aggregate[algo] = {"iqm": iqm(values), "interval": bootstrap_interval(values),
                               "num_runs": len(values), "games": used}
    return {"games": per_game, "missing": missing, "aggregate": aggregate,
            "reference": reference}


def figure(game: str, found: dict, path: Path, algos, published: dict | None = None) -> Path:
    """Evaluation curves of every algorithm on one game: mean over seeds, min-max band;
    an algorithm keeps its colour (its place in ``algos``) on every game. ``published``
    (see ``write``) adds its value on this game as a black cross."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for algo, item in found.items():
        n = min(len(c) for c in item["curves"])
        steps = np.array([point[0] for point in item["curves"][0][:n]])
        values = np.array([[point[1] for point in c[:n]] for c in item["curves"]], float)
        color = f"C{list(algos).index(algo) % 10}"
        label = f"{algo} ({len(values)} seeds)"
        # a peer's own curve (header "curve" says what it measures) is not qlearn's greedy
        # evaluation: dashed, with the finals (min, mean, max) as a point at the last step
        peer_curve = "curve" in item["header"]
        if n == 1 or peer_curve:
            finals = np.asarray(item["finals"], float)
            mean, last = finals.mean(), item["header"].get("final_step", steps[-1])
            ax.errorbar([last], [mean], yerr=[[mean - finals.min()], [finals.max() - mean]],
                        color=color, fmt="o", capsize=4,
                        label=f"{label}, final" + ("" if peer_curve else " only"))
            if n == 1:
                continue
        ax.plot(steps, values.mean(0), color=color, linestyle="--" if peer_curve else "-",
                label=f"{algo}, its own test during training" if peer_curve else label)
        ax.fill_between(steps, values.min(0), values.max(0), color=color, alpha=0.2,
                        linewidth=0)
    if published and game in published["values"]:
        ax.plot([published["step"]], [published["values"][game]], "kx", markersize=9,
                markeredgewidth=2, label=f"{published['label']}, published")
    episodes = {item["header"]["settings"]["num_eval_episodes"] for item in found.values()}
    ax.set_title(game)
    ax.set_xlabel("environment steps")
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.set_ylabel(f"greedy return ({'/'.join(map(str, sorted(episodes)))} episodes)")
    # below the axes, where it cannot hide a curve or the published point
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize="small")
    ax.grid(alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def _number(value: float) -> str:
    return "n/a" if value != value else f"{value:.2f}"


def game_table(found: dict, algos) -> list[str]:
    """The Markdown table of one game, one row per algorithm ("not run yet" if absent)."""
    lines = ["| algorithm | preset | env steps | final return, IQM | 95% interval | seeds | "
             "wall s | sticky p | eval epsilon | eval episodes | commit |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for algo in algos:
        if algo not in found:
            lines.append(f"| {algo} | | | not run yet | | | | | | | |")
            continue
        item = found[algo]
        settings, header = item["header"]["settings"], item["header"]
        low, high = item["interval"]
        wall = "n/a" if item["wall_s"] is None else f"{item['wall_s']:,.0f}"
        steps = header.get("final_step")
        lines.append(f"| {algo} | {settings['preset']} | "
                     f"{'n/a' if steps is None else f'{steps:,}'} | {_number(item['iqm'])} | "
                     f"[{_number(low)}, {_number(high)}] | {item['num_seeds']} | {wall} | "
                     f"{settings['repeat_action_probability']} | {settings['eval_epsilon']} | "
                     f"{settings['num_eval_episodes']} | {header.get('commit', '')[:7]} |")
    return lines


def published_line(game: str, found: dict, published: dict) -> str:
    """The published value on one game and the rows whose IQM ends below it."""
    value = published["values"][game]
    below = [algo for algo, item in found.items() if item["iqm"] < value]
    verdict = (f"rows ending below it: {', '.join(below)}." if below else
               "every row here ends above it." if found else "no row has run yet.")
    return (f"Published at {published['step']:,} env steps: {published['label']}, "
            f"{value:.1f} ({published['source']}); {verdict}")


def markdown(summary: dict, algos, figure_paths: dict, doc: Path,
             findings: dict | None = None, title: str = "MinAtar suite",
             intro: str = SUITE_INTRO, published: dict | None = None) -> str:
    """The whole page; ``figure_paths``: game -> PNG written (linked relative to doc);
    ``findings``: game -> what its table shows, read (Markdown, below its figure);
    ``published``: see ``write``."""
    findings = findings or {}
    reference = summary["reference"]
    out = [f"# {title}", "", intro, ""]
    for game, found in summary["games"].items():
        out += [f"## {game}", "", *game_table(found, algos), ""]
        if published and game in published["values"]:
            out += [published_line(game, found, published), ""]
        if game in figure_paths:
            rel = os.path.relpath(figure_paths[game], Path(doc).parent)
            out += [f"![{game}: greedy return against env steps, mean over seeds with "
                    f"min-max band]({rel})", ""]
        if game in findings:
            out += [findings[game].strip(), ""]
    out += [f"## Over games, normalised by {reference}", "",
            f"Each run's final return divided by {reference}'s IQM final on the same game, "
            f"pooled over the games where both ran (games where {reference}'s IQM is 0 "
            f"are left out); the interval resamples the pooled runs.", "",
            "| algorithm | normalised IQM | 95% interval | runs | games |",
            "| --- | --- | --- | --- | --- |"]
    for algo in algos:
        item = summary["aggregate"].get(algo)
        if item is None:
            out.append(f"| {algo} | not run yet | | | |")
            continue
        low, high = item["interval"]
        out.append(f"| {algo} | {_number(item['iqm'])} | [{_number(low)}, {_number(high)}] "
                   f"| {item['num_runs']} | {len(item['games'])} |")
    out += ["", "## Machines and commands", ""]
    for found in summary["games"].values():
        for item in found.values():
            header = item["header"]
            host = header.get("machine", {})
            out.append(f"- {header['job']}: commit {header.get('commit', '')[:12]}"
                       f"{' (uncommitted changes)' if header.get('dirty') else ''}, "
                       f"{host.get('platform', '?')}, "
                       f"{host['cpu_model'] + ', ' if host.get('cpu_model') else ''}"
                       f"{_cpus(host)}, "
                       f"jax {host.get('jax', '?')} on {host.get('device', '?')}; "
                       f"`{header.get('command', '')}`")
    missing = summary["missing"]
    out += ["", "## Not run yet", "", ", ".join(missing) if missing else "none", ""]
    return "\n".join(out)


def _cpus(host: dict) -> str:
    """"2 CPUs", or "1 of 2 CPUs" for a job pinned to a share of them."""
    usable, count = host.get("cpus_usable"), host.get("cpu_count", "?")
    return f"{usable} of {count} CPUs" if usable not in (None, count) else f"{count} CPUs"


def write(results_dir: Path, doc: Path, figures: Path, games, algos,
          reference: str = "dqn", title: str = "MinAtar suite", intro: str = SUITE_INTRO,
          name: str = "minatar", findings_dir: Path | None = None,
          published: dict | None = None) -> dict:
    """Write the page ``doc`` and a PNG per game with results under ``figures``
    (``<name>_<game>.png``); a game's findings (what its results show, and why) are
    ``<findings_dir>/<game>.md`` (default ``results_dir/findings``). ``published``: a
    figure from the literature per game, {"label", "source", "step", "values": {game:
    value}}, shown under each table (with the rows that end below it) and in the
    figures."""
    summary = summarise(results_dir, games, algos, reference)
    notes = Path(findings_dir) if findings_dir else Path(results_dir) / "findings"
    findings = {game: path.read_text() for game in games
                if (path := notes / f"{game}.md").exists()}
    paths = {game: figure(game, found, Path(figures) / f"{name}_{game}.png", algos,
                          published)
             for game, found in summary["games"].items() if found}
    Path(doc).parent.mkdir(parents=True, exist_ok=True)
    Path(doc).write_text(markdown(summary, algos, paths, doc, findings, title, intro,
                                  published))
    return summary
