"""Tabular run folders: TD control or dynamic programming on a finite MDP, and the
lecture's GridWorld sequence, written through ``qlearn.experiment.run_folder``.

Run folder of ``run_tabular`` (``qlearn tabular``)::

    RUN/
      config.json        algo, env, every option, format version
      metrics.csv        TD: one row per evaluation per seed; planning: one per iteration
      q_table.npy        TD: [num_seeds, S, A] final tables; planning: [S, A] Q*
      v.npy, policy.npy  planning: V [S] and the greedy policy [S]
      episode_returns.npy  TD counted in episodes: [num_seeds, num_episodes]
      learning_curve.png exact greedy return against env steps (TD), or per iteration
      policy.png, policy.txt   grids: greedy arrows over the V heat map (TD: seed 0)
      policy_iteration.png     policy iteration on grids: every step

Folder of ``run_gridworld`` (``qlearn gridworld``): config.json, policy_iteration.png,
q_learning.png, exploration.png, q_table.npy ([2, S, A]: epsilon-greedy, greedy only)
and gridworld.txt (the report it returns).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qlearn.errors import ConfigError
from qlearn.experiment.run_folder import (RunWriter, hold, same_config, versioned, write_atomic,
                                         write_config)
from qlearn.tabular import td
from qlearn.tabular.td_config import (ALL_ALGOS, EVALUATIONS, PLANNING_ALGOS,
                                       GridworldConfig, validate_gridworld)
# metrics.csv columns of TD runs after "seed" (then "wall_s"); the names shared with DQN
# runs (step, eval_return_mean, train_episode_return, epsilon) mean the same, so
# `qlearn plot` overlays both. eval_return_mean here is EXACT (see td.greedy_return).
TD_COLUMNS = ("step", "episodes", "terminations", "eval_return_mean", "train_episode_return",
              "start_value", "mean_abs_td_error", "max_abs_q_error", "epsilon")
_PLANNING_COLUMNS = {
    "value_iteration": ("seed", "step", "iteration", "max_abs_change"),
    "policy_iteration": ("seed", "step", "iteration", "start_value", "policy_changes",
                         "eval_return_mean"),
}


@dataclass(frozen=True)
class TabularResult:
    """What a tabular run found (its folder holds the rest).

    Attributes:
      algo: the algorithm run.
      greedy_return: exact return of the greedy policy within the time limit (TD: mean
        over seeds).
      policy_text: the grid of greedy arrows over V (None for non-grid MDPs).
      start_value: planning: V(start) of the solution; None for TD.
      num_iterations: planning: sweeps (value iteration) or improvement steps (policy
        iteration); None for TD.
      num_seeds: TD: seeds trained (1 for planning).
      step: TD: the mean env steps of the last evaluation (None for planning).
      optimal_return: TD: the optimal greedy return (None without a finite Q*).
      max_q_error: TD: max |Q - Q*| over seeds at the end (None without a finite Q*).
    """

    algo: str
    greedy_return: float
    policy_text: str | None = None
    start_value: float | None = None
    num_iterations: int | None = None
    num_seeds: int = 1
    step: int | None = None
    optimal_return: float | None = None
    max_q_error: float | None = None


# Written last by every tabular command: a folder without it holds an unfinished run.
DONE = "result.json"


def check_out(out: Path, config: dict) -> None:
    """ConfigError if ``out`` holds another run, or this run finished. A folder that the
    same command left unfinished (interrupted, or its first write failed) is accepted:
    the run starts again and rewrites every file (tabular runs are short and keep no
    checkpoints)."""
    if (Path(out) / DONE).exists() or same_config(out, config) is False:
        raise ConfigError("out", str(out), "already holds a run; choose another folder")


def _finish(out: Path, result):
    """Write ``result`` (a dataclass) as RUN/result.json, the file that marks the run
    finished; returns it."""
    write_atomic(out / DONE, (json.dumps(dataclasses.asdict(result), indent=1, default=float) + "\n")
                 .encode())
    return result


def validate(env_id: str, algo: str, config: td.TDConfig, run: td.TDRunConfig,
             evaluation: str = "exact"):
    """Check a tabular run before anything is written; returns the env's MDP.

    Raises:
      ConfigError: an unknown env id or algo, or a bad option (one line).
    """
    from qlearn.envs import registry

    mdp = registry.make_mdp(env_id)
    if algo not in ALL_ALGOS:
        raise ConfigError("algo", algo, f"allowed: {', '.join(ALL_ALGOS)}")
    if evaluation not in EVALUATIONS:
        raise ConfigError("evaluation", evaluation, f"allowed: {', '.join(EVALUATIONS)}")
    td.validate(config, run)
    return mdp


def run_tabular(env_id: str, algo: str, config: td.TDConfig, run: td.TDRunConfig, out: Path,
                evaluation: str = "exact", progress: bool = True) -> TabularResult:
    """TD control from experience (``td.ALGOS``, options ``config``, length ``run``) or
    planning (``PLANNING_ALGOS``, with ``config.gamma``; policy iteration's policy
    ``evaluation`` "exact" or "iterative") on ``env_id``, into the run folder ``out``.

    Raises:
      ConfigError: bad input, or ``out`` already holds a run (before anything is written).
    """
    mdp = validate(env_id, algo, config, run, evaluation)
    if algo in PLANNING_ALGOS:
        written = versioned({"algo": algo, "env": env_id, "gamma": config.gamma,
                             "evaluation": evaluation})
    else:
        written = versioned({"algo": config.algo, "env": env_id,
                             "tabular": dataclasses.asdict(config),
                             "run": dataclasses.asdict(run)})
    with hold(out):
        out = Path(out)
        check_out(out, written)
        if algo in PLANNING_ALGOS:
            return _finish(out, _run_planning(mdp, env_id, algo, config.gamma, evaluation,
                                              out, written))
        return _finish(out, _run_td(mdp, env_id, config, run, out, progress, written))


def _grid_pictures(out: Path, mdp, v, title: str, policy=None, q=None) -> str | None:
    """policy.png and policy.txt for grid MDPs; returns the text (None for non-grids)."""
    from qlearn.tabular import figures

    if mdp.grid_shape is None:
        return None
    text = figures.render_text(mdp, v, policy=policy, q=q, title=title)
    (out / "policy.txt").write_text(text + "\n")
    figures.policy_figure(mdp, [dict(v=v, policy=policy, q=q, title=title)],
                          out / "policy.png")
    return text


def _run_planning(mdp, env_id, algo, gamma, evaluation, out: Path,
                  config: dict) -> TabularResult:
    from qlearn.experiment import plots
    from qlearn.tabular import figures, planning

    rows = []
    if algo == "value_iteration":
        result = planning.value_iteration(mdp, gamma)
        for k, residual in enumerate(result.residuals, start=1):
            rows.append({"seed": 0, "step": k, "iteration": k, "max_abs_change": residual})
    else:
        result = planning.policy_iteration(mdp, gamma, evaluation=evaluation)
        for k, step in enumerate(result.history):
            rows.append({"seed": 0, "step": k, "iteration": k,
                         "start_value": float(mdp.start_prob @ step.v),
                         "policy_changes": step.num_changed,
                         "eval_return_mean": planning.finite_horizon_return(mdp, step.policy)})
    v, q, policy = result.v, result.q, result.policy
    RunWriter(out, config, tensorboard=False, rows=rows,
              columns=_PLANNING_COLUMNS[algo]).close()
    np.save(out / "q_table.npy", q)
    np.save(out / "v.npy", v)
    np.save(out / "policy.npy", policy)
    text = _grid_pictures(out, mdp, v, f"{algo} on {env_id}, gamma={gamma:g}", policy=policy)
    if algo == "policy_iteration" and mdp.grid_shape is not None:
        panels = [dict(v=s.v, policy=s.policy, title=f"step {k}: {s.num_changed} changed")
                  for k, s in enumerate(result.history)]
        figures.policy_figure(mdp, panels, out / "policy_iteration.png",
                              suptitle=f"policy iteration on {env_id}, gamma={gamma:g}")
        curve = [{"seed": 0, "step": r["step"], "eval_return_mean": r["eval_return_mean"]}
                 for r in rows]
        plots.learning_curves({env_id: curve}, out / "learning_curve.png",
                              title=f"policy iteration on {env_id} (x: iteration)")
    return TabularResult(algo=algo, greedy_return=planning.finite_horizon_return(mdp, policy),
                         policy_text=text, start_value=float(mdp.start_prob @ v),
                         num_iterations=result.num_iterations)


def _run_td(mdp, env_id, config, run, out: Path, progress: bool,
            written: dict) -> TabularResult:
    from qlearn.envs import registry
    from qlearn.experiment import plots
    from qlearn.experiment.clock import process_seconds
    from qlearn.experiment.progress import ProgressBar
    from qlearn.tabular import planning

    env, env_params = registry.make(env_id)
    try:
        q_star = planning.value_iteration(mdp, config.gamma).q
    except planning.PlanningError:
        q_star = None  # no finite Q* under this gamma: the metric stays NaN
    learner = td.make_trainer(config, run, env, env_params, q_star=q_star)
    writer = RunWriter(out, written, tensorboard=False,
                       columns=("seed", *TD_COLUMNS, "wall_s"))
    rows: list[dict] = []
    bar = ProgressBar(run.budget, unit=run.unit, value_label="greedy") if progress else None

    def on_chunk(metrics, _elapsed):
        wall = round(process_seconds(), 3)
        chunk = [{"seed": seed, **{k: metrics[k][seed].item() for k in TD_COLUMNS},
                  "wall_s": wall} for seed in range(run.num_seeds)]
        writer.append(chunk)
        rows.extend(chunk)
        if bar is not None:
            done = metrics["step" if run.total_steps is not None else "episodes"]
            bar.update(int(np.min(done)), float(np.mean(metrics["eval_return_mean"])))

    with bar or contextlib.nullcontext():
        state, _ = td.train(learner, on_chunk=on_chunk)
    writer.close()
    q = np.asarray(state.q)
    np.save(out / "q_table.npy", q)
    if run.num_episodes is not None:
        np.save(out / "episode_returns.npy", np.asarray(state.episode_returns))
    plots.learning_curves({f"{config.algo} on {env_id}": rows}, out / "learning_curve.png",
                          title=f"tabular {config.algo} on {env_id}: exact greedy return")
    last = rows[-run.num_seeds:]
    text = _grid_pictures(out, mdp, q[0].max(-1), f"{config.algo} on {env_id}, seed 0: "
                          f"greedy arrows, max_a Q", q=q[0])
    optimal = error = None
    if q_star is not None:
        optimal = planning.finite_horizon_return(
            mdp, planning.optimal_policy(mdp, q_star, config.gamma))
        error = max(r["max_abs_q_error"] for r in last)
    return TabularResult(algo=config.algo, policy_text=text,
                         greedy_return=float(np.mean([r["eval_return_mean"] for r in last])),
                         num_seeds=run.num_seeds,
                         step=int(np.mean([r["step"] for r in last])),
                         optimal_return=optimal, max_q_error=error)


def run_gridworld(config: GridworldConfig, out: Path) -> str:
    """The lecture's sequence on an N x N sparse-reward GridWorld, into the folder ``out``;
    returns the report (also written to gridworld.txt).

    1. policy iteration from "always move right": arrows and V after every step;
    2. greedy arrows of tabular Q-learning after ``num_episodes`` episodes;
    3. exploration: greedy-only from a zero table never reaches the goal, epsilon-greedy does.

    Raises:
      ConfigError: a bad option, ``out`` already holds a run, or gamma = 1 (policy
        iteration from "always right" cannot evaluate it), before anything is written.
    """
    validate_gridworld(config)
    written = versioned({"algo": "gridworld", **dataclasses.asdict(config)})
    with hold(out):
        out = Path(out)
        check_out(out, written)
        report = _gridworld(config, out, written)
        _finish(out, GridworldResult(report))
    return report


@dataclass(frozen=True)
class GridworldResult:
    """What result.json of a gridworld run holds: the report (also gridworld.txt)."""

    report: str


def _gridworld(config: GridworldConfig, out: Path, written: dict) -> str:
    """``run_gridworld``'s work, its folder held and checked."""
    from qlearn.envs.gridworld import RIGHT, always_action, make_env, make_gridworld
    from qlearn.tabular import figures, planning

    c, n = config, config.size
    mdp = make_gridworld(n, n, slip_prob=c.slip_prob, max_steps_in_episode=max(100, 4 * n * n))
    name = f"{n}x{n} GridWorld" + (f", slip {c.slip_prob:g}" if c.slip_prob else "")

    # 1. Policy iteration from "always move right" (raises PlanningError under gamma = 1).
    pi = planning.policy_iteration(mdp, c.gamma, always_action(mdp, RIGHT))
    texts = []
    for k, step in enumerate(pi.history):
        what = "start: always move right" if k == 0 else f"{step.num_changed} states changed"
        texts.append(figures.render_text(mdp, step.v, policy=step.policy,
                                         title=f"policy iteration step {k} ({what})"))
    texts.append(f"stable after {pi.num_iterations} improvement steps (gamma={c.gamma:g})")

    # 2. Tabular Q-learning, epsilon-greedy; 3. the same with epsilon = 0.
    env, env_params = make_env(mdp)
    run = td.TDRunConfig(total_steps=None, num_episodes=c.num_episodes,
                         num_evals=td.default_num_evals(c.num_episodes),
                         num_seeds=c.num_seeds, seed=c.seed)
    results = {}
    for label, epsilon in ((f"epsilon-greedy (eps={c.epsilon:g})", c.epsilon),
                           ("greedy only (eps=0)", 0.0)):
        td_config = td.TDConfig(algo="q_learning", gamma=c.gamma,
                                learning_rate=c.learning_rate, epsilon_start=epsilon,
                                epsilon_end=epsilon)
        state, metrics = td.train(td.make_trainer(td_config, run, env, env_params, q_star=pi.q))
        returns = np.asarray(state.episode_returns)
        results[label] = dict(q=np.asarray(state.q[0]), successes=returns > 0,
                              metrics=metrics)
    eps_label, greedy_label = list(results)
    q0 = results[eps_label]["q"]
    learned = figures.render_text(mdp, q0.max(-1), q=q0, title=(
        f"Q-learning after {c.num_episodes} episodes ({eps_label}, alpha="
        f"{c.learning_rate:g}), seed 0: greedy arrows, max_a Q"))
    decision = mdp.reachable & np.array([cell not in figures.NO_DECISION
                                         for cell in "".join(mdp.cells)])
    greedy_q_star = pi.q[np.arange(mdp.num_states), np.argmax(q0, -1)]
    agree = int((greedy_q_star >= pi.v - 1e-9)[decision].sum())
    texts += [learned, f"its greedy action is an optimal one in {agree} of "
              f"{int(decision.sum())} states"]
    for label, res in results.items():
        found = res["successes"].sum(1)
        texts.append(f"{label}: reached the goal in {found.mean():.1f} of {c.num_episodes} "
                     f"episodes on average over {c.num_seeds} seeds "
                     f"(min {found.min()}, max {found.max()})")

    write_config(out, written)
    panels = [dict(v=s.v, policy=s.policy, title="step 0: always right" if k == 0
                   else f"step {k}: {s.num_changed} changed")
              for k, s in enumerate(pi.history)]
    figures.policy_figure(mdp, panels, out / "policy_iteration.png",
                          suptitle=f"policy iteration on the {name}, gamma={c.gamma:g}")
    figures.policy_figure(mdp, [dict(v=q0.max(-1), q=q0,
                                     title=f"Q-learning, {c.num_episodes} episodes"),
                                dict(v=pi.v, policy=pi.policy,
                                     title="optimal (policy iteration)")],
                          out / "q_learning.png", ncols=2,
                          suptitle=f"greedy arrows over max_a Q on the {name}")
    figures.exploration_figure(mdp, {k: results[k] for k in (greedy_label, eps_label)},
                               out / "exploration.png")
    np.save(out / "q_table.npy", np.stack([results[k]["q"] for k in results]))
    report = "\n\n".join(texts)
    (out / "gridworld.txt").write_text(report + "\n")
    return report
