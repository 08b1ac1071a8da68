"""The deep-RL commands of ``qlearn``: train, collect, compare, sweep, demo, evaluate, plot.

``qlearn train --algo NAME`` (a row of ``qlearn.agents.algorithms``): every field of the
chosen algorithm's config and of TrainConfig is a flag (``learning_rate`` -> ``--learning-rate``;
``num_seeds`` is ``--seeds``; see ``qlearn.cli.flags``). ``--distributed apex`` runs it
with Ape-X actors on Ray (``qlearn.distributed.apex``), whose ``ApexConfig`` fields are
flags too (``--num-actors``, ...). Bad input is one line on stderr and exit status 2,
before anything is compiled or written. Handlers parse, call ``qlearn.api`` and print.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from qlearn.cli.flags import add_config_flags, given, parse_path
from qlearn.errors import ConfigError, RunFolderError, TrainingInterrupted
from qlearn.experiment.run_folder import check_output_path


# TrainConfig fields that are not alternatives of a comparison.
_NOT_COMPARED = ("env", "num_seeds", "diagnose_overestimation", "preset")


def algo_in(argv: list[str]) -> str:
    """The value of ``--algo`` on a train or compare command line (default dqn); it
    decides which agent's fields are flags."""
    from qlearn.agents.algorithms import config_class

    algo = "dqn"
    for i, arg in enumerate(argv):
        if arg == "--algo" and i + 1 < len(argv):
            algo = argv[i + 1]
        elif arg.startswith("--algo="):
            algo = arg.split("=", 1)[1]
    config_class(algo)  # ConfigError for an unknown name
    return algo


def add_parsers(sub, algo: str = "dqn") -> None:
    """Add the deep-RL commands to the subparsers ``sub``; ``train`` and ``compare`` take
    the flags of ``algo``'s config."""
    from qlearn.agents.algorithms import ALGORITHMS
    from qlearn.distributed.apex_config import ApexConfig
    from qlearn.loops.train_config import TrainConfig

    titles = ", ".join(row.title for row in ALGORITHMS.values())
    algos = "; ".join(f"{row.name}: {row.summary}" for row in ALGORITHMS.values())
    train = sub.add_parser("train", help=f"train an agent ({titles}; default: DQN on "
                           f"CartPole-v1)",
                           description="Train an agent. The flags below are those of "
                           f"--algo {algo}; see qlearn train --algo NAME --help for another.")
    train.add_argument("--algo", choices=tuple(ALGORITHMS), default=None,
                       help=f"{algos} (default: dqn)")
    row = ALGORITHMS[algo]
    add_config_flags(train, TrainConfig, group="run, environment and evaluation")
    add_config_flags(train, row.config_class, group=row.cli_group, groups=row.help_groups)
    train.add_argument("--out", type=parse_path, default=None,
                       help="run folder (default: runs/dqn-ENV-TIMESTAMP)")
    train.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    train.add_argument("--track", action="append", default=None, metavar="NAME",
                       help="also log to wandb (Weights & Biases, qlearn[wandb]), mlflow "
                       "(qlearn[mlflow]) or a tracker's module:Class; repeatable (every "
                       "run logs to TensorBoard, metrics.csv and training.csv; a resumed "
                       "run goes on in the trackers it used)")
    train.add_argument("--no-tensorboard", action="store_true",
                       help="write no TensorBoard event files")
    train.add_argument("--stop-at-return", dest="stop_at_return", type=float, default=None,
                       metavar="R", help="end the run once --stop-patience evaluations in "
                       "a row average at least R (mean over seeds), with a checkpoint and "
                       "the final files (default: run to --total-steps)")
    train.add_argument("--stop-patience", dest="stop_patience", type=int, default=None,
                       metavar="K", help="evaluations in a row for --stop-at-return "
                       "(default: 1)")
    train.add_argument("--resume", type=parse_path, default=None, metavar="RUN",
                       help="continue RUN from its newest checkpoint (no other config flags)")
    train.add_argument("--distributed", choices=("apex",), default=None,
                       help="apex: distributed actors + replay + one learner on Ray "
                            "(host-loop envs; needs qlearn[ray]); the flags below "
                            "--num-actors ... --ray-address configure it")
    add_config_flags(train, ApexConfig, group="Ape-X (with --distributed apex)")

    collect = sub.add_parser(
        "collect", help="write a dataset of transitions for offline training",
        description="Step ENV with a fixed behaviour policy and write the transitions "
                    "(a .npz; see qlearn.replay.dataset). Train on it with qlearn train "
                    "--offline DATA.")
    collect.add_argument("--env", required=True)
    collect.add_argument("--policy", default="random",
                         help="random, or a run folder (its final seed-0 parameters with "
                              "the exploration of the end of its training)")
    collect.add_argument("--steps", type=int, default=100_000, help="env steps to collect")
    collect.add_argument("--out", type=parse_path, required=True, help="dataset file (.npz)")
    collect.add_argument("--seed", type=int, default=0)
    collect.add_argument("--num-envs", dest="num_envs", type=int, default=16)

    compare = sub.add_parser(
        "compare", help="a grid of configurations x seeds, with a table and figures",
        description="Every config flag takes comma-separated alternatives; the grid is "
                    "their product. Example: qlearn compare --double-q false,true --seeds 10. "
                    f"The flags below are those of --algo {algo}; see qlearn compare --algo "
                    "NAME --help for another.")
    compare.add_argument("--algo", choices=tuple(ALGORITHMS), default=None,
                         help="the agent every configuration trains, as for train "
                              "(default: dqn)")
    add_config_flags(compare, TrainConfig, skip=_NOT_COMPARED, as_lists=True,
                     group="run, environment and evaluation")
    add_config_flags(compare, row.config_class, as_lists=True, group=row.cli_group,
                     groups=row.help_groups)
    compare.add_argument("--env", default="CartPole-v1")
    compare.add_argument("--seeds", dest="num_seeds", type=int, default=5)
    compare.add_argument("--out", type=parse_path, default=None,
                         help="folder (default: runs/compare-TIMESTAMP)")
    compare.add_argument("--no-progress", action="store_true")

    sweep = sub.add_parser(
        "sweep", help="a grid, random or Optuna search from a spec file, locally or on Ray",
        description="Train every trial of SPEC (YAML or JSON; see examples/sweep_cartpole.yaml "
                    "and qlearn.experiment.sweep), each a vmapped batch of seeds, and write "
                    "one folder: table.csv, table.md, figures and runs/<trial>/. Running the "
                    "same spec into the same folder again skips finished trials and resumes "
                    "interrupted ones.")
    sweep.add_argument("spec", type=parse_path, metavar="SPEC")
    sweep.add_argument("--backend", choices=("local", "ray", "vmap"), default=None,
                       help="local: trials one after another here; ray: each a Ray task "
                            "(pip install 'qlearn[ray]'); vmap: trials x seeds in one program "
                            "per group differing only in floats (JAX-native envs) (default: "
                            "the spec's backend, else local)")
    sweep.add_argument("--out", type=parse_path, default=None,
                       help="sweep folder (default: runs/sweep-<SPEC name>)")
    sweep.add_argument("--ray-address", default=None, metavar="ADDR",
                       help="Ray cluster to use, e.g. ray://head:10001 or auto (default: "
                            "$RAY_ADDRESS, else a local Ray instance)")
    sweep.add_argument("--num-cpus-per-trial", dest="num_cpus_per_trial", type=float,
                       default=None, metavar="N", help="Ray: CPUs per trial (default: the "
                       "spec's resources.num_cpus, else 1)")
    sweep.add_argument("--num-gpus-per-trial", dest="num_gpus_per_trial", type=float,
                       default=None, metavar="N", help="Ray: GPUs per trial (default: the "
                       "spec's resources.num_gpus, else 0)")
    sweep.add_argument("--max-retries", dest="max_retries", type=int, default=None,
                       metavar="N", help="Ray: retries of a failed or killed trial (default: "
                       "the spec's max_retries, else 3)")
    sweep.add_argument("--no-progress", action="store_true")

    demo = sub.add_parser("demo", help="reproducible experiments")
    demo.add_argument("name", choices=("overestimation",))
    demo.add_argument("--seeds", type=int, default=10)
    demo.add_argument("--out", type=parse_path, default=None,
                      help="folder (default: runs/demo-NAME-TIMESTAMP)")
    demo.add_argument("--no-progress", action="store_true")

    evaluate = sub.add_parser("evaluate", help="greedy returns of a saved run")
    evaluate.add_argument("run", type=parse_path)
    evaluate.add_argument("--episodes", type=int, default=10)
    evaluate.add_argument("--seed", type=int, default=1, help="evaluation seed")
    evaluate.add_argument("--params", choices=("final", "best"), default="final",
                          help="final parameters, or those of the best evaluation")
    evaluate.add_argument("--video", type=parse_path, nargs="?", const=True, default=None,
                          metavar="PATH", help="also write a video of one greedy episode "
                          "(.mp4 or .gif; default RUN/video.mp4)")

    from qlearn.experiment.run_folder import METRIC_COLUMNS

    plot = sub.add_parser("plot", help="overlay learning curves of runs",
                          description="One curve per run folder (the mean over its seeds, "
                          "a band from min to max), labelled by the folder's name, titled "
                          "with the runs' algorithms and envs.")
    plot.add_argument("runs", type=parse_path, nargs="+", metavar="RUN",
                      help="run folders (train, tabular, a sweep's or compare's runs/*)")
    plot.add_argument("--metric", default="eval_return_mean",
                      help=f"the metrics.csv column to draw: one of "
                           f"{', '.join(METRIC_COLUMNS[2:])} (default: eval_return_mean)")
    plot.add_argument("--out", type=parse_path, default=None, metavar="FILE",
                      help="figure file, .png, .pdf or .svg (default: "
                           "RUN/learning_curves.png of the first RUN)")


def _cmd_train(args) -> int:
    import qlearn.api as api
    from qlearn.experiment import trackers
    from qlearn.agents.algorithms import algorithm_of, config_class
    from qlearn.distributed.apex_config import ApexConfig
    from qlearn.loops.train_config import TrainConfig

    agent_fields = given(args, config_class(args.algo or "dqn"))
    train_fields = given(args, TrainConfig)
    apex_fields = given(args, ApexConfig)
    if args.stop_patience is not None and args.stop_at_return is None:
        raise ConfigError("stop_patience", args.stop_patience, "needs --stop-at-return")
    stopping = {} if args.stop_at_return is None else dict(
        stop_at_return=args.stop_at_return,
        stop_patience=1 if args.stop_patience is None else args.stop_patience)
    if args.resume is not None:
        if stopping:
            raise ConfigError("stop_at_return", args.stop_at_return, "cannot be combined "
                              "with --resume (a run resumes with its own config.json)")
        if args.distributed is not None:
            raise ConfigError("distributed", args.distributed, "cannot be combined with "
                              "--resume (a run resumes with its own config.json)")
        config_flags = sorted({**agent_fields, **train_fields, **apex_fields})
        if args.algo is not None:
            raise ConfigError("algo", args.algo, "cannot be combined with --resume (a run "
                              "resumes with its own config.json)")
        if config_flags or args.out is not None:
            field = config_flags[0] if config_flags else "out"
            value = {**agent_fields, **train_fields, **apex_fields}.get(field, str(args.out))
            raise ConfigError(field, value,
                              "cannot be combined with --resume (a run resumes with its own "
                              "config.json)")
        api.enable_compilation_cache()
        out = args.resume
        try:
            result = api.resume(out, progress=not args.no_progress,
                                tensorboard=not args.no_tensorboard, track=args.track)
        except TrainingInterrupted as stopped:
            return _interrupted(stopped, out)
        return _report(result, out)
    # the same resolution as qlearn.train's (an env's own preset, Ape-X's loop)
    run = api.resolve_run(args.algo, distributed=args.distributed or "", **agent_fields,
                          **train_fields, **apex_fields)
    track = trackers.resolve(args.track)  # refused before a folder is named
    name = f"{algorithm_of(run.agent).name}-{run.train.env}-{time.strftime('%Y%m%d-%H%M%S')}"
    out = check_output_path(args.out or Path("runs") / name)
    api.enable_compilation_cache()
    try:
        result = api.train(run, out=out, progress=not args.no_progress,
                           tensorboard=not args.no_tensorboard, track=track, **stopping)
    except TrainingInterrupted as stopped:
        return _interrupted(stopped, out)
    return _report(result, out)


def _interrupted(stopped: TrainingInterrupted, out: Path) -> int:
    name = signal.Signals(stopped.signum).name
    if stopped.checkpoint is None:  # before its first chunk ended: nothing to save
        print(f"qlearn: {name} before training began; nothing to save; the same command "
              f"starts it again", file=sys.stderr)
    else:
        print(f"qlearn: {name} at step {stopped.step}: checkpoint {stopped.checkpoint}; "
              f"resume with: qlearn train --resume {out}", file=sys.stderr)
    return 128 + stopped.signum


def _report(result, out: Path) -> int:
    from qlearn.experiment.results import CHECKPOINTS

    rows = result.metrics
    last = [r for r in rows if r["step"] == rows[-1]["step"]]
    mean = sum(r["eval_return_mean"] for r in last) / len(last)
    best = {}  # each seed's best evaluation (the one best.msgpack holds)
    for r in rows:
        if r["eval_return_mean"] == r["eval_return_mean"]:  # not NaN
            best[r["seed"]] = max(best.get(r["seed"], -float("inf")), r["eval_return_mean"])
    best_mean = sum(best.values()) / max(1, len(best))
    seeds = f" (mean of {len(last)} seeds)" if len(last) > 1 else ""
    if result.stopped_early:
        seeds += f", stopped early: {result.stopped_early}"
    print(f"final greedy return {mean:.1f} at step {int(last[0]['step'])}{seeds}; best "
          f"{best_mean:.1f}, its parameters in {out / CHECKPOINTS['best']}; run folder: {out}")
    return 0


def _cmd_compare(args) -> int:
    from qlearn.agents.algorithms import config_class
    from qlearn.loops.train_config import TrainConfig

    agent = config_class(args.algo or "dqn")
    grid = {**given(args, agent), **given(args, TrainConfig, skip=_NOT_COMPARED)}
    out = args.out or Path("runs") / f"compare-{time.strftime('%Y%m%d-%H%M%S')}"
    return _run_compare(grid, agent(), args.env, args.num_seeds, out,
                        not args.no_progress, {})


def _run_compare(grid, config, env, seeds, out, progress, options) -> int:
    import qlearn.api as api

    out = check_output_path(out)
    api.enable_compilation_cache()
    try:
        api.compare(grid, config, env=env, seeds=seeds, out=out, progress=progress, **options)
    except TrainingInterrupted as stopped:
        print(f"qlearn: interrupted at step {stopped.step}; the comparison in {out} is "
              f"incomplete; continue it with the same command and --out {out}",
              file=sys.stderr)
        return 128 + stopped.signum
    print((out / "table.md").read_text())
    print(f"figures and runs in {out}")
    return 0


def _cmd_sweep(args) -> int:
    import qlearn.api as api

    if args.ray_address is not None and args.backend != "ray":
        raise ConfigError("ray_address", args.ray_address, "needs --backend ray")
    out = check_output_path(args.out or Path("runs") / f"sweep-{args.spec.stem}")
    api.enable_compilation_cache()
    try:
        result = api.sweep(args.spec, out, backend=args.backend, ray_address=args.ray_address,
                           num_cpus_per_trial=args.num_cpus_per_trial,
                           num_gpus_per_trial=args.num_gpus_per_trial,
                           max_retries=args.max_retries, progress=not args.no_progress,
                           announce=lambda line: print(f"qlearn: {line}", file=sys.stderr))
    except TrainingInterrupted as stopped:
        print(f"qlearn: interrupted at step {stopped.step}; the sweep in {out} is incomplete; "
              f"continue it with the same command", file=sys.stderr)
        return 128 + stopped.signum
    if result.table:
        print((out / "table.md").read_text())
    for label, why in result.failed.items():
        print(f"qlearn: trial {label} failed: {why}", file=sys.stderr)
    print(f"{len(result.runs)} of {len(result.runs) + len(result.failed)} trials done; "
          f"table, figures and runs in {out}")
    return 1 if result.failed else 0


# Maximisation bias (Sutton & Barto, Example 6.7) with DQN against Double DQN.
_OVERESTIMATION_DEMO = dict(
    # the published figure's settings: a slow target copy, no norm, a constant step size
    # of 1e-2 (the decoupled estimate corrects only as far as online and target differ)
    config=dict(learning_starts=500, buffer_size=5_000, epsilon_decay_steps=5_000,
                epsilon_end=0.1, target_update_period=2_000, norm="none",
                learning_rate_decay=False, learning_rate=1e-2),
    options=dict(total_steps=20_000, eval_period=1_000, num_eval_episodes=100),
    env="MaximizationBias")


def _cmd_demo(args) -> int:
    from qlearn.agents.configs import DQNConfig

    demo = _OVERESTIMATION_DEMO
    out = args.out or Path("runs") / f"demo-{args.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    return _run_compare({"double_q": [False, True]}, DQNConfig(**demo["config"]),
                        demo["env"], args.seeds, out, not args.no_progress, demo["options"])


def _cmd_collect(args) -> int:
    import qlearn.api as api

    check_output_path(args.out)
    if args.out.exists():
        raise ConfigError("out", str(args.out), "already exists; choose another file")
    api.enable_compilation_cache()
    path = api.collect(args.env, args.policy, args.steps, out=args.out, seed=args.seed,
                       num_envs=args.num_envs)
    print(f"wrote {args.steps} transitions of {args.env} to {path}")
    return 0


def _cmd_evaluate(args) -> int:
    import qlearn.api as api

    from qlearn.experiment import video

    video_path = None if args.video in (None, True) else args.video
    if args.video is not None:
        video_path = video.output_path(args.run, video_path)  # checked before evaluating
    api.enable_compilation_cache()
    returns = api.evaluate(args.run, episodes=args.episodes, seed=args.seed, which=args.params)
    for seed, row in enumerate(returns):
        print(f"seed {seed}: mean {row.mean():.1f}  std {row.std():.1f}  "
              f"min {row.min():.1f}  max {row.max():.1f}  ({len(row)} episodes)")
    print(f"all seeds: mean {returns.mean():.1f}")
    if args.video is not None:
        path, total, num_frames = api.record_video(args.run, video_path, seed=args.seed,
                                                   which=args.params)
        print(f"video of one episode of seed 0 (return {total:.1f}, {num_frames} frames): "
              f"{path}")
    return 0


def _cmd_plot(args) -> int:
    from qlearn.experiment import plots
    from qlearn.experiment.run_folder import METRIC_COLUMNS, read_metrics

    if args.metric not in METRIC_COLUMNS[2:]:
        raise ConfigError("metric", args.metric, f"allowed: {', '.join(METRIC_COLUMNS[2:])}")
    out = args.out if args.out is not None else Path(args.runs[0]) / "learning_curves.png"
    for path in (*args.runs, out):
        try:
            str(path).encode("utf-8")
        except UnicodeEncodeError:  # a name of bytes that are not UTF-8 (surrogates)
            raise RunFolderError(f"{str(path)!r}: the name is not UTF-8 text, which a "
                                 f"figure cannot show; rename it") from None
    plots.check_figure_path(out)
    names = [Path(run).name or str(run) for run in args.runs]
    labels = names if len(set(names)) == len(names) else [str(run) for run in args.runs]
    runs = {label: read_metrics(run) for label, run in zip(labels, args.runs)}
    for run, rows in zip(args.runs, runs.values()):
        if not rows:
            raise RunFolderError(f"{run}: no metrics rows yet (the run has not evaluated); "
                                 f"nothing to plot")
    path = plots.learning_curves(runs, out, column=args.metric,
                                 title=_plot_title(args.runs))
    print(f"wrote {path}")
    return 0


def _plot_title(runs) -> str | None:
    """"<algorithm> on <env>" for each different pair among the runs' config.json (a
    folder with metrics.csv alone adds none); None when there is none."""
    from qlearn.agents.algorithms import ALGORITHMS
    from qlearn.experiment.run_folder import read_config

    pairs = []
    for run in runs:
        try:
            config = read_config(run)
        except RunFolderError:
            continue
        algo = config.get("algo", "?")
        title = ALGORITHMS[algo].title if algo in ALGORITHMS else str(algo)
        env = config.get("train", {}).get("env") or config.get("env", "?")
        if f"{title} on {env}" not in pairs:
            pairs.append(f"{title} on {env}")
    if not pairs:
        return None
    return "; ".join(pairs[:3]) + ("; ..." if len(pairs) > 3 else "")


HANDLERS = {"train": _cmd_train, "collect": _cmd_collect, "compare": _cmd_compare,
            "sweep": _cmd_sweep, "demo": _cmd_demo, "evaluate": _cmd_evaluate,
            "plot": _cmd_plot}
