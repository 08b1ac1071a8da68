"""The ``qlearn tabular`` and ``qlearn gridworld`` commands.

Flags come from ``qlearn.cli.flags``: those of ``qlearn.tabular.td.TDConfig`` and
``TDRunConfig`` (``--episodes``, ``--seeds``, ...) for ``tabular``, of
``qlearn.tabular.td_config.GridworldConfig`` (``--slip``, ...) for ``gridworld``; none of
them, nor the env ids (``qlearn.envs.tabular_ids``), loads JAX, so help is quick.
The handlers parse, call ``qlearn.experiment.tabular_run`` (which writes the run folder)
and print; bad input is a ConfigError before anything is compiled or written.

    qlearn tabular --env FrozenLake-v1 --algo q_learning --seeds 16 --total-steps 200000
    qlearn tabular --env CliffWalking --algo value_iteration --gamma 1
    qlearn gridworld --size 5 --episodes 200
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from qlearn.cli.flags import add_config_flags, given, parse_path
from qlearn.experiment.run_folder import check_output_path, hold
from qlearn.errors import ConfigError, is_int


def add_parsers(sub, flags: bool = True) -> None:
    """Add ``tabular`` and ``gridworld`` to the CLI's subparsers ``sub``; without
    ``flags`` only their names and help lines (``qlearn --help``)."""
    tab = sub.add_parser(
        "tabular", help="tabular TD control or dynamic programming on a finite MDP")
    grid = sub.add_parser(
        "gridworld", help="the lecture's GridWorld: policy iteration, Q-learning, exploration")
    if not flags:
        return
    from qlearn.envs.tabular_ids import tabular_ids
    from qlearn.tabular import td_config as td

    tab.add_argument("--env", default="GridWorld-5x5", metavar="ENV",
                     help="one of "
                          f"{', '.join(tabular_ids(False))} (default: GridWorld-5x5)")
    tab.add_argument("--algo", default="q_learning", metavar="ALGO",
                     help=f"one of {', '.join(td.ALL_ALGOS)} (default: q_learning)")
    add_config_flags(tab, td.TDRunConfig, types={"total_steps": int, "num_episodes": int},
                     shown_defaults={"num_episodes": "500 unless --total-steps",
                                     "num_evals": "the largest divisor of the budget <= 20"})
    add_config_flags(tab, td.TDConfig, skip=("algo",))
    tab.add_argument("--evaluation", default="exact", metavar="METHOD",
                     help="policy evaluation of policy_iteration: "
                          f"{' or '.join(td.EVALUATIONS)} (default: exact)")
    tab.add_argument("--out", type=parse_path, default=None,
                     help="run folder (default: runs/tabular-ENV-ALGO-TIMESTAMP)")
    tab.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    add_config_flags(grid, td.GridworldConfig)
    grid.add_argument("--out", type=parse_path, default=None,
                      help="folder for the figures (default: runs/gridworld-TIMESTAMP)")


def _cmd_tabular(args) -> int:
    """``qlearn tabular``: TD control from experience, or planning, into a run folder."""
    from qlearn.experiment import tabular_run
    from qlearn.tabular import td

    run_fields = given(args, td.TDRunConfig)
    if "num_episodes" in run_fields and "total_steps" in run_fields:
        raise ConfigError("episodes", run_fields["num_episodes"],
                          "give either --episodes or --total-steps, not both")
    if "total_steps" in run_fields:
        run_fields.setdefault("num_episodes", None)
    budget = run_fields.get("total_steps", run_fields.get("num_episodes",
                                                          td.TDRunConfig.num_episodes))
    if "num_evals" not in run_fields:
        ok = is_int(budget) and budget >= 1
        run_fields["num_evals"] = td.default_num_evals(budget) if ok else 1
    run = td.TDRunConfig(**run_fields)
    algo = args.algo if args.algo in td.ALGOS else "q_learning"  # planning: only gamma
    config = td.TDConfig(algo=algo, **given(args, td.TDConfig, skip=("algo",)))
    out = check_output_path(args.out or Path("runs") / (
        f"tabular-{args.env}-{args.algo}-{time.strftime('%Y%m%d-%H%M%S')}"))
    with hold(out):  # one writer per run folder
        result = tabular_run.run_tabular(args.env, args.algo, config, run, out,
                                         evaluation=args.evaluation,
                                         progress=not args.no_progress)
    if result.policy_text is not None:
        print(result.policy_text)
    if args.algo in tabular_run.PLANNING_ALGOS:
        summary = (f"value iteration: {result.num_iterations} sweeps"
                   if args.algo == "value_iteration" else
                   f"policy iteration: {result.num_iterations} improvement steps")
        print(f"{summary}; V(start) = {result.start_value:.6f}; greedy return within the "
              f"time limit {result.greedy_return:.4f}; run folder: {out}")
        return 0
    line = (f"greedy return within the time limit {result.greedy_return:.4f} (exact, mean "
            f"over {result.num_seeds} seed(s)) after {result.step} env steps")
    if result.optimal_return is not None:
        line += f"; optimal {result.optimal_return:.4f}; max |Q - Q*| {result.max_q_error:.4g}"
    print(f"{line}; run folder: {out}")
    return 0


def _cmd_gridworld(args) -> int:
    """``qlearn gridworld``: the lecture's sequence on an N x N sparse-reward GridWorld."""
    from qlearn.experiment import tabular_run

    config = dataclasses.replace(tabular_run.GridworldConfig(),
                                 **given(args, tabular_run.GridworldConfig))
    out = check_output_path(args.out or Path("runs") / f"gridworld-"
                            f"{time.strftime('%Y%m%d-%H%M%S')}")
    with hold(out):  # one writer per run folder
        print(tabular_run.run_gridworld(config, out))
    print(f"\nfigures: {out / 'policy_iteration.png'}, {out / 'q_learning.png'}, "
          f"{out / 'exploration.png'}")
    return 0


HANDLERS = {"tabular": _cmd_tabular, "gridworld": _cmd_gridworld}
