"""The MinAtar suite: five games x algorithms x 3 vmapped seeds, 1M env steps each.

    python benchmarks/minatar_suite.py --list                 # which jobs are done / missing
    python benchmarks/minatar_suite.py                        # run every missing job
    python benchmarks/minatar_suite.py --jobs Breakout-MinAtar__pqn,Breakout-MinAtar__dqn
    python benchmarks/minatar_suite.py --workers 2            # two jobs at once, a core each
    python benchmarks/minatar_suite.py --report               # docs/results/minatar.md
    python benchmarks/minatar_suite.py --total-steps 20000 --seeds 2 \\
        --jobs Breakout-MinAtar__dqn --results-dir /tmp/minatar-smoke       # a smoke run

A job is one (game, algorithm): ``qlearn.train`` with the algorithm's preset (``ALGOS``;
its sticky actions and evaluation epsilon kept), 3 seeds vmapped, a greedy evaluation of
32 episodes every 50k env steps. It trains into the run folder
``RESULTS/runs/<game>__<algo>/`` and, when done, writes ``RESULTS/<game>__<algo>.jsonl``:
a header line (commit, command, machine, wall seconds, resolved settings), then one line
per seed with its evaluation curve [[step, mean return], ...] and its final return. Only
jobs without a result file run; a run folder left by a killed job is resumed
(``qlearn.resume``), one holding other settings is refused. Each job runs in a process of
its own, one at a time; with ``--workers N``, N at a time, each pinned to its own share of
the usable CPUs (a one-CPU share also turns XLA's multi-threaded Eigen off), which on a
small CPU gets more env steps per hour out of the machine than one job spread over every
core: small vmapped networks do not keep many cores busy. Either way a job's wall seconds
are its own, on the CPUs it had (its header records them): qlearn's ``wall_s`` of the last
evaluation, from process start (imports and compiling included) to the end, summed over
resumed processes (work redone after a kill is not counted). SIGTERM or SIGINT stops the
running jobs at their next chunk with a checkpoint. Progress: one JSON line per evaluation.

A new algorithm is one entry of ``ALGOS``: its qlearn algorithm name and a preset of
``qlearn.presets`` whose values are that algorithm's config fields. Rainbow's ablation
(``ABLATION``, run by ``benchmarks/rainbow.py``) adds "dqn+<part>" jobs: the DQN preset
with one part of rainbow-minatar's, in the same folder and files.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import minatar_report  # noqa: E402

GAMES = ("Asterix-MinAtar", "Breakout-MinAtar", "Freeway-MinAtar", "Seaquest-MinAtar",
         "SpaceInvaders-MinAtar")
# name in the suite -> qlearn algorithm (``qlearn algos``) and its MinAtar preset
ALGOS = {
    "dqn": dict(algo="dqn", preset="minatar"),
    "rainbow": dict(algo="dqn", preset="rainbow-minatar"),
    "pqn": dict(algo="pqn", preset="pqn-minatar"),
    "qr_dqn": dict(algo="qr_dqn", preset="qr-dqn-minatar"),
    "iqn": dict(algo="iqn", preset="iqn-minatar"),
}
# Rainbow's ablation (``benchmarks/rainbow.py``): one part of rainbow-minatar's at a time
# on top of the DQN preset; "dqn+<part>" jobs in the same folder, files and runner. The
# values are read from the preset when a job resolves (``part_options``).
PARTS = {
    "double": ("double_q",),
    "dueling": ("dueling",),
    "per": ("prioritized_replay", "priority_exponent", "importance_exponent_start",
            "importance_exponent_end"),
    "n_step": ("n_step",),
    "c51": ("distributional", "num_atoms", "v_min", "v_max"),
    "noisy": ("noisy_nets", "noisy_sigma0", "epsilon_start", "epsilon_end",
              "epsilon_schedule"),  # noisy nets explore by noise alone: epsilon 0
}
ABLATION = {f"dqn+{part}": dict(algo="dqn", preset="minatar", part=part) for part in PARTS}
# other libraries' rows of the same tables (their result files are written by their own
# benchmark: purejaxql's pqn_minatar.py at this budget, ``pqn_minatar.py --suite``)
PEERS = ("purejaxql",)
TOTAL_STEPS = 1_000_000
SEEDS = 3
EVAL_PERIOD = 50_000
EVAL_EPISODES = 32
# how a job is driven, not what it learns: at most 100k env steps redone after a kill;
# two checkpoints kept (a DQN checkpoint holds the 100k replay of every seed)
CHECKPOINT_PERIOD = 100_000
KEEP_CHECKPOINTS = 2
# the run settings every job takes from the suite (``resolve``), never from a diagnosis
SUITE_FIELDS = ("env", "preset", "num_seeds", "total_steps", "eval_period",
                "num_eval_episodes", "keep_checkpoints", "checkpoint_period")
RESULTS = ROOT / "benchmarks" / "results" / "minatar"
DOC = ROOT / "docs" / "results" / "minatar.md"
FIGURES = ROOT / "docs" / "results" / "figures"


def job_names() -> list[str]:
    """Every job of the suite, "<game>__<algo>", game by game."""
    return [f"{game}__{algo}" for game in GAMES for algo in ALGOS]


def split_job(job: str) -> tuple[str, str]:
    """(game, algo) of a job name; SystemExit naming the allowed ones otherwise."""
    game, _, algo = job.partition("__")
    if game not in GAMES or algo not in {**ALGOS, **ABLATION}:
        raise SystemExit(f"minatar_suite: unknown job {job!r}; allowed: game__algo with "
                         f"game in {', '.join(GAMES)} and algo in "
                         f"{', '.join([*ALGOS, *ABLATION])}")
    return game, algo


def entry_of(algo: str) -> dict:
    """The suite's entry of an algorithm name, an ablation's "dqn+<part>" included."""
    return {**ALGOS, **ABLATION}[algo]


def part_options(part: str) -> dict:
    """The agent fields of one part of Rainbow, with rainbow-minatar's values."""
    from qlearn.presets import PRESETS

    rainbow = PRESETS["rainbow-minatar"]["agent"]
    return {name: rainbow[name] for name in PARTS[part]}


def resolve(game: str, algo: str, total_steps: int, seeds: int, options: dict | None = None):
    """(agent config, TrainConfig) of a job: the preset's values (the preset names its
    algorithm), an ablation's part, ``options`` (agent fields a diagnosis changes), then
    the suite's length, seeds, evaluation and checkpointing (a run shorter than the
    suite's keeps its number of evaluations and checkpoints)."""
    from qlearn.api import make_configs
    from qlearn.errors import ConfigError

    options = dict(options or {})
    owned = sorted(set(options) & set(SUITE_FIELDS))
    if owned:
        raise ConfigError(owned[0], options[owned[0]], "is set by the suite for every "
                          f"job ({', '.join(SUITE_FIELDS)}); change an agent field")
    entry = entry_of(algo)
    options = {**(part_options(entry["part"]) if "part" in entry else {}), **options}
    scale = min(1.0, total_steps / TOTAL_STEPS)  # a shorter run: as many evals, checkpoints
    return make_configs(entry["algo"], preset=entry["preset"], env=game, num_seeds=seeds,
                        **options,
                        total_steps=total_steps, eval_period=max(1, int(EVAL_PERIOD * scale)),
                        num_eval_episodes=EVAL_EPISODES, keep_checkpoints=KEEP_CHECKPOINTS,
                        checkpoint_period=max(1, int(CHECKPOINT_PERIOD * scale)))


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def cpu_model() -> str:
    """The CPU's model and cache size (Linux's /proc/cpuinfo; else what ``platform``
    knows): hosts of one kind of cloud machine differ, and wall seconds with them."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    fields: dict = {}
    for line in lines:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    cache = fields.get("cache size")
    return ", ".join(filter(None, [fields.get("model name"), cache and f"cache {cache}"]))


def machine() -> dict:
    """The machine a job ran on (JAX imported), and where qlearn was imported from."""
    import jax

    import qlearn

    device = jax.devices()[0]
    return {"platform": platform.platform(), "cpu_model": cpu_model(),
            "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "cpus_usable": len(os.sched_getaffinity(0)),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "jax": jax.__version__, "jax_backend": jax.default_backend(),
            "device": f"{device.platform}:{device.device_kind}",
            "load_avg_start": round(os.getloadavg()[0], 2),
            "qlearn_from": str(Path(qlearn.__file__).resolve().parent)}


def settings(agent_config, train_config, entry: dict) -> dict:
    """The resolved settings a result file records."""
    return {"algo": entry["algo"], "preset": train_config.preset, "env": train_config.env,
            **({"rainbow_part": entry["part"]} if "part" in entry else {}),
            "total_steps": train_config.total_steps, "num_seeds": train_config.num_seeds,
            "num_envs": train_config.num_envs, "eval_period": train_config.eval_period,
            "num_eval_episodes": train_config.num_eval_episodes,
            "eval_epsilon": train_config.eval_epsilon,
            "repeat_action_probability": train_config.repeat_action_probability,
            "agent": dataclasses.asdict(agent_config)}


def seed_lines(rows: list[dict]) -> list[dict]:
    """One line per seed: its evaluation curve [[step, mean return], ...] and final."""
    seeds = sorted({int(r["seed"]) for r in rows})
    lines = []
    for seed in seeds:
        curve = [[int(r["step"]), float(r["eval_return_mean"])] for r in rows
                 if int(r["seed"]) == seed and r["eval_return_mean"] == r["eval_return_mean"]]
        lines.append({"kind": "seed", "seed": seed, "curve": curve,
                      "final_return": curve[-1][1] if curve else None})
    return lines


def write_result(path: Path, header: dict, rows: list[dict]) -> None:
    """The job's result file, written atomically (the header, then a line per seed)."""
    lines = [header, *seed_lines(rows)]
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(line) + "\n" for line in lines))
    tmp.replace(path)


def _same_run(run_dir: Path, agent_config, train_config, algo_name: str) -> bool:
    from qlearn.experiment.configs import comparable
    from qlearn.experiment.run_folder import config_dict, read_config

    def core(data):
        data = comparable(data)
        return {k: data.get(k) for k in ("algo", "agent", "train")}

    return core(read_config(run_dir)) == core(config_dict(algo_name, agent_config,
                                                          train_config))


def run_job(job: str, results_dir: Path, total_steps: int, seeds: int, command: str,
            options: dict | None = None) -> int:
    """Train (or resume, or collect a finished run of) one job and write its result file;
    ``options``: agent fields changed from the job's own (``resolve``). Returns the
    process exit status."""
    import qlearn
    from qlearn.agents.algorithms import algo_name
    from qlearn.errors import TrainingInterrupted
    from qlearn.experiment.results import is_finished
    from qlearn.experiment.run_folder import read_metrics

    game, algo = split_job(job)
    qlearn.api.enable_compilation_cache()
    agent_config, train_config = resolve(game, algo, total_steps, seeds, options)
    run_dir = results_dir / "runs" / job
    host = machine()
    # The code that trains is the checkout as this process starts: a commit made while
    # the job runs must not be credited with its result.
    commit = _git("rev-parse", "HEAD")
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no"))

    def on_chunk(rows):
        returns = [round(r["eval_return_mean"], 3) for r in rows]
        print(json.dumps({"job": job, "step": int(rows[0]["step"]), "returns": returns,
                          "mean": round(sum(returns) / len(returns), 3),
                          "wall_s": rows[0]["wall_s"]}), flush=True)

    resumed = (run_dir / "config.json").exists()
    if resumed and not _same_run(run_dir, agent_config, train_config, algo_name(agent_config)):
        print(f"minatar_suite: {run_dir} holds a run of other settings; delete it or "
              f"choose another --results-dir", file=sys.stderr)
        return 2
    finished = resumed and is_finished(run_dir)  # killed after training, before its file
    try:
        if finished:
            rows = read_metrics(run_dir)
        elif resumed:
            print(json.dumps({"job": job, "resuming": str(run_dir)}), flush=True)
            rows = qlearn.resume(run_dir, on_chunk=on_chunk).metrics
        else:
            rows = qlearn.train(agent_config, train_config=train_config, out=run_dir,
                                on_chunk=on_chunk).metrics
    except TrainingInterrupted as stopped:
        print(json.dumps({"job": job, "interrupted_at": stopped.step,
                          "checkpoint": str(stopped.checkpoint)}), flush=True)
        return 128 + stopped.signum
    header = {"kind": "header", "job": job, "game": game, "algo": algo,
              "commit": commit, "dirty": dirty,
              "command": command, "machine": {**host, "load_avg_end":
                                              round(os.getloadavg()[0], 2)},
              "wall_s": max(r["wall_s"] for r in rows), "resumed": resumed and not finished,
              "final_step": int(max(r["step"] for r in rows)), "run_dir": str(run_dir),
              "settings": settings(agent_config, train_config, entry_of(algo)),
              **({"options": options} if options else {})}
    write_result(results_dir / f"{job}.jsonl", header, rows)
    finals = [line["final_return"] for line in seed_lines(rows)]
    print(json.dumps({"job": job, "done": str(results_dir / f"{job}.jsonl"),
                      "finals": finals, "wall_s": header["wall_s"]}), flush=True)
    return 0


def job_status(job: str, results_dir: Path) -> str:
    """"done" (result file), "partial" (a run folder, no result file) or "missing"."""
    if (results_dir / f"{job}.jsonl").exists():
        return "done"
    return "partial" if (results_dir / "runs" / job / "config.json").exists() else "missing"


def worker_cpus(workers: int) -> list[list[int]]:
    """The usable CPUs in ``workers`` contiguous shares, one per concurrent job."""
    cpus = sorted(os.sched_getaffinity(0))
    if not 1 <= workers <= len(cpus):
        raise ValueError(f"--workers {workers}: between 1 and this machine's "
                         f"{len(cpus)} usable CPUs")
    return [cpus[i * len(cpus) // workers:(i + 1) * len(cpus) // workers]
            for i in range(workers)]


def cpus_flag(cpus: list[int] | None) -> list[str]:
    """The hidden ``--cpus`` argument that pins a job's process (none: not pinned)."""
    return ["--cpus", ",".join(map(str, cpus))] if cpus is not None else []


def pin(cpus: str | None) -> None:
    """Pin this process to ``--cpus``'s list; called before JAX starts its backend, which
    sizes its threads by the CPUs it may use."""
    if cpus:
        os.sched_setaffinity(0, [int(cpu) for cpu in cpus.split(",")])


def job_env(cpus: list[int] | None) -> dict:
    """A job's environment: the qlearn this process would import (PYTHONPATH made
    cwd-proof) and, on a one-CPU share, XLA's Eigen kept to that one thread."""
    env = dict(os.environ)
    if env.get("PYTHONPATH"):
        env["PYTHONPATH"] = os.pathsep.join(str(Path(p).resolve())
                                            for p in env["PYTHONPATH"].split(os.pathsep) if p)
    if cpus is not None and len(cpus) == 1:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_cpu_multi_thread_eigen=false"
    return env


def run_jobs(jobs: list[str], results_dir: Path, total_steps: int, seeds: int,
             command: str, workers: int = 1) -> int:
    """Each job without a result file, in order, each in a fresh process, ``workers`` at
    a time (more than one: each on its share of the CPUs, ``worker_cpus``);
    SIGTERM/SIGINT is passed on to the running jobs as SIGTERM (they checkpoint and
    stop) and no later job starts. Returns 0 when every job ended well."""
    stopping, running = [], {}  # running: process -> (job, its CPUs)

    def forward(signum, _frame):
        stopping.append(signum)
        for proc in running:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, forward)
    free = worker_cpus(workers) if workers > 1 else [None]
    pending, status = list(jobs), 0
    while running or (pending and not stopping):
        while pending and free and not stopping:
            job = pending.pop(0)
            if job_status(job, results_dir) == "done":
                print(json.dumps({"job": job, "skipped": "result file exists"}), flush=True)
                continue
            cpus = free.pop(0)
            proc = subprocess.Popen([sys.executable, __file__, "--run-job", job,
                                     "--results-dir", str(results_dir), "--total-steps",
                                     str(total_steps), "--seeds", str(seeds),
                                     "--command", command, *cpus_flag(cpus)],
                                    env=job_env(cpus))
            running[proc] = (job, cpus)
        for proc in [proc for proc in running if proc.poll() is not None]:
            job, cpus = running.pop(proc)
            free.append(cpus)
            if proc.returncode != 0:
                print(json.dumps({"job": job, "exit_status": proc.returncode}), flush=True)
                status = status or proc.returncode
        if running:
            time.sleep(0.2)
    return status


def print_list(results_dir: Path, jobs: list[str] | None = None) -> None:
    for job in jobs or job_names():
        print(json.dumps({"job": job, "status": job_status(job, results_dir)}))


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """The options a suite-style front end shares (this one, ``rainbow.py``)."""
    parser.add_argument("--list", action="store_true", help="show which jobs are done")
    parser.add_argument("--report", action="store_true", help="write the results page")
    parser.add_argument("--results-dir", type=Path, default=RESULTS)
    parser.add_argument("--total-steps", type=int, default=TOTAL_STEPS,
                        help="env steps per job (a smoke test; needs --results-dir)")
    parser.add_argument("--seeds", type=int, default=SEEDS,
                        help="seeds per job (a smoke test; needs --results-dir)")
    parser.add_argument("--workers", type=int, default=1,
                        help="jobs at once, each pinned to its share of the CPUs")


def checked_results_dir(parser: argparse.ArgumentParser, args) -> tuple[Path, bool]:
    """(the results folder, whether it is the suite's own); a smoke run's settings never
    land in the suite's folder."""
    results_dir = args.results_dir.resolve()
    real = results_dir == RESULTS.resolve()
    try:
        worker_cpus(args.workers)
    except ValueError as error:
        parser.error(str(error))
    if real and (args.total_steps, args.seeds) != (TOTAL_STEPS, SEEDS):
        parser.error("--total-steps and --seeds other than the suite's need a "
                     "--results-dir of their own")
    return results_dir, real


def command_line(argv) -> str:
    """The shell command that reruns this process (cwd and PYTHONPATH included)."""
    prefix = f"PYTHONPATH={shlex.quote(os.environ['PYTHONPATH'])} " \
        if os.environ.get("PYTHONPATH") else ""
    return f"cd {shlex.quote(os.getcwd())} && {prefix}" + shlex.join(
        [sys.executable, sys.argv[0], *(argv if argv is not None else sys.argv[1:])])


# Young & Tian (2019)'s DQN (the ``minatar`` preset's source) at 1M env steps, read from
# the pixels of their learning-curve figure (``img/learning_curves.gif`` of
# kenjyoung/MinAtar; MinAtar has no frame skip, so its frames are env steps): the moving
# average of 100 training episodes (epsilon-greedy, 6 actions, sticky actions 0.1), mean
# of 30 runs. Not a greedy evaluation, so a greedy final should reach it. Asterix's curve
# climbs steeply through 1M (5.6 to 8.3 within 50k env steps either side).
PUBLISHED = {
    "label": "Young & Tian's DQN", "step": 1_000_000,
    "source": "Young & Tian 2019, their learning-curve figure in the MinAtar repository, "
              "read at 1M frames: the moving average of 100 training episodes, "
              "epsilon-greedy, 30 runs",
    "values": {"Asterix-MinAtar": 7.0, "Breakout-MinAtar": 9.2, "Freeway-MinAtar": 47.7,
               "Seaquest-MinAtar": 1.0, "SpaceInvaders-MinAtar": 32.7},
}


def write_report(results_dir: Path = RESULTS, doc: Path = DOC,
                 figures: Path = FIGURES) -> dict:
    """docs/results/minatar.md and one figure per game from the result files; returns
    the summary (``minatar_report.summarise``)."""
    return minatar_report.write(results_dir, doc, figures, GAMES, [*ALGOS, *PEERS],
                                reference="dqn", published=PUBLISHED)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", default="", help="comma-separated game__algo (default: all)")
    add_run_options(parser)
    parser.add_argument("--doc", type=Path, default=None,
                        help="results page (default: docs/results/minatar.md for the "
                             "suite's folder, else RESULTS_DIR/minatar.md)")
    parser.add_argument("--run-job", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--command", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--cpus", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    results_dir, real = checked_results_dir(parser, args)
    if args.run_job:
        pin(args.cpus)
        return run_job(args.run_job, results_dir, args.total_steps, args.seeds,
                       args.command or "")
    if args.list:
        print_list(results_dir)
        return 0
    if args.report:
        doc = args.doc or (DOC if real else results_dir / "minatar.md")
        summary = write_report(results_dir, doc, doc.parent / "figures")
        print(json.dumps({"report": str(doc), "jobs_done": sum(
            len(per_game) for per_game in summary["games"].values())}))
        return 0
    jobs = [job for job in args.jobs.split(",") if job] or job_names()
    for job in jobs:
        split_job(job)
    results_dir.mkdir(parents=True, exist_ok=True)
    return run_jobs(jobs, results_dir, args.total_steps, args.seeds, command_line(argv),
                    args.workers)


if __name__ == "__main__":
    sys.exit(main())
