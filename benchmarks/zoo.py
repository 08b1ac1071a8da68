"""qlearn's DQN presets against Stable-Baselines3 DQN with the RL Zoo's hyperparameters.

For each task, in one session and each run a fresh process: qlearn with its preset for
the task (CartPole-v1: the defaults, no preset), all ``--seeds`` vmapped in one process
(host-loop tasks, LunarLander-v3, and every task with ``--per-seed-processes``: one
process per seed, the time to score then being one seed's),
then SB3's DQN with the values of the RL Zoo's ``hyperparams/dqn.yml`` (``ZOO`` below),
one process per seed (``--sb3-seeds``), run by ``--peer-python`` (a venv with
stable-baselines3, torch and gymnasium[box2d]).

Printed, one JSON object per line: a line per child process (``"kind": "run"``) and a
line per task (``"kind": "task"``) with, for each library:

* final score: each seed's last greedy evaluation (>= 20 episodes), and over the seeds
  their IQM (mean of the middle 50%, ``scipy.stats.trim_mean(x, 0.25)``'s cut) and a 95%
  percentile bootstrap interval of the IQM (seeds resampled with replacement, 2000
  resamples). With one seed the interval is that seed's score.
* time to score: wall seconds from the child process's start (interpreter start, read
  from /proc, so imports and compiling count) to the first evaluation whose mean is
  >= the task's goal, per seed; the task line gives the median over seeds (a seed that
  never reaches the goal counts as infinite; the median is null when it is) and how many
  reached it.
* ``ratio_sb3_over_qlearn``: SB3's median time to score over qlearn's.

How each side evaluates (greedy, every ``--eval-period`` env steps and at the end):

* qlearn: ``num_eval_episodes=20`` at every evaluation (the final one is the final
  score). Its evaluations run inside its compiled loop and their time is included in
  its wall, as is compiling: ``qlearn.train`` does not turn on the persistent
  compilation cache, so every qlearn process compiles from scratch (cold). With
  ``--seeds N`` vmapped, one qlearn process trains all N seeds in the time reported
  (its ``wall_s`` column is the process's wall clock, the same for every seed), while
  each SB3 process trains one seed.
* SB3: 10 episodes (``evaluate_policy(deterministic=True)`` on a separate env) every
  ``--eval-period`` steps for the time to score, and 20 at the end for the final score.
  The time spent in these evaluations is measured and subtracted from SB3's wall, so
  SB3 is not charged for them. torch keeps its default thread count (here all cores of
  the machine).

A preset missing from ``qlearn.presets`` is reported (``preset_missing``) and the task
runs with qlearn's defaults instead, so the harness can be tried before the presets
exist. ``--time-limit`` caps each child's wall (training stops, and for SB3 its final
evaluation runs after the cap); a run it stopped says ``stopped_by_time_limit``, and its
final score is that of its last evaluation, not of the full budget.

The machine's load average (``os.getloadavg()``) is recorded at the start and end of
every child and task: these timings are only comparable between runs on an equally
loaded machine.

    PYTHONPATH=src .venv/bin/python benchmarks/zoo.py --seeds 10 --sb3-seeds 2 \\
        --peer-python /tmp/sb3-venv/bin/python --out-json zoo.jsonl
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

# rl-baselines3-zoo, hyperparams/dqn.yml (DLR-RM/rl-baselines3-zoo, master): the DQN
# values for these tasks; n_timesteps is the zoo's budget. The zoo tunes LunarLander-v2;
# Gymnasium 1.x has only LunarLander-v3 (the same task with bug fixes), run with the same
# values. All use policy "MlpPolicy".
ZOO = {
    "CartPole-v1": dict(n_timesteps=50_000, learning_rate=2.3e-3, batch_size=64,
                        buffer_size=100_000, learning_starts=1000, gamma=0.99,
                        target_update_interval=10, train_freq=256, gradient_steps=128,
                        exploration_fraction=0.16, exploration_final_eps=0.04,
                        net_arch=[256, 256]),
    "Acrobot-v1": dict(n_timesteps=100_000, learning_rate=6.3e-4, batch_size=128,
                       buffer_size=50_000, learning_starts=0, gamma=0.99,
                       target_update_interval=250, train_freq=4, gradient_steps=-1,
                       exploration_fraction=0.12, exploration_final_eps=0.1,
                       net_arch=[256, 256]),
    "MountainCar-v0": dict(n_timesteps=120_000, learning_rate=4e-3, batch_size=128,
                           buffer_size=10_000, learning_starts=1000, gamma=0.98,
                           target_update_interval=600, train_freq=16, gradient_steps=8,
                           exploration_fraction=0.2, exploration_final_eps=0.07,
                           net_arch=[256, 256]),
    "LunarLander-v3": dict(n_timesteps=100_000, learning_rate=6.3e-4, batch_size=128,
                           buffer_size=50_000, learning_starts=0, gamma=0.99,
                           target_update_interval=250, train_freq=4, gradient_steps=-1,
                           exploration_fraction=0.12, exploration_final_eps=0.1,
                           net_arch=[256, 256]),
}
# The zoo's score to reach (the mean of one evaluation >= GOAL).
GOALS = {"CartPole-v1": 475.0, "Acrobot-v1": -80.0, "MountainCar-v0": -110.0,
         "LunarLander-v3": 150.0}
# qlearn's preset for each task ("" = the defaults) and whether it runs on the host loop.
PRESETS = {"CartPole-v1": "", "Acrobot-v1": "acrobot", "MountainCar-v0": "mountaincar",
           "LunarLander-v3": "lunarlander"}
HOST_LOOP = {"LunarLander-v3"}
FINAL_EPISODES = 20
SB3_EVAL_EPISODES = 10
MARK = "ZOO-RESULT "


def process_seconds() -> float:
    """Wall seconds since this process started (from /proc, as qlearn's wall_s)."""
    try:
        with open(f"/proc/{os.getpid()}/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return time.time() - _IMPORTED


_IMPORTED = time.time()


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def first_reaching(rows: list[dict], goal: float):
    """(wall_s, step) of the first row whose eval mean is >= goal, else (None, None)."""
    for row in rows:
        if row["eval_return_mean"] == row["eval_return_mean"] and \
                row["eval_return_mean"] >= goal:
            return row["wall_s"], row["step"]
    return None, None


# ---------------------------------------------------------------- children


def child_qlearn(task: str, seeds: int, seed: int, eval_period: int, total_steps,
                 time_limit: float) -> dict:
    import signal
    import threading

    from qlearn import presets
    from qlearn.api import make_configs, train
    from qlearn.errors import TrainingInterrupted

    preset, missing = PRESETS[task], None
    if preset and preset not in presets.PRESETS:   # test the harness with the defaults
        missing, preset = f"qlearn has no preset {preset!r}; ran the defaults", "none"
        try:
            presets.resolve("none", {}, {})
        except Exception:  # noqa: BLE001 - an older qlearn: "" is the defaults
            preset = ""
    options = dict(env=task, seeds=seeds, seed=seed, out=None, tensorboard=False,
                   eval_period=eval_period, num_eval_episodes=FINAL_EPISODES)
    if total_steps:
        options["total_steps"] = total_steps
    if task in HOST_LOOP:
        options["loop"] = "host"
    config, train_config = make_configs(
        preset=preset or None, num_seeds=seeds,
        **{k: v for k, v in options.items() if k not in ("seeds", "out", "tensorboard")})
    seen, stopped = [], None
    if time_limit:  # SIGTERM: qlearn stops after its current chunk
        timer = threading.Timer(max(0.0, time_limit - process_seconds()),
                                lambda: os.kill(os.getpid(), signal.SIGTERM))
        timer.daemon = True
        timer.start()
    try:
        train(config, train_config=train_config, out=None, tensorboard=False,
              on_chunk=seen.extend)
    except TrainingInterrupted as stop:
        stopped = stop.step if hasattr(stop, "step") else True
    wall = process_seconds()
    rows = [dict(seed=r["seed"] + seed, step=r["step"],
                 eval_return_mean=r["eval_return_mean"], wall_s=r["wall_s"])
            for r in seen if r["eval_return_mean"] == r["eval_return_mean"]]
    per_seed = {}
    for row in rows:
        per_seed.setdefault(row["seed"], []).append(row)
    out = {"library": "qlearn", "task": task, "preset": "" if preset == "none" else preset,
           "preset_missing": missing, "loop": train_config.loop,
           "total_steps": train_config.total_steps, "vmapped_seeds": seeds,
           "stopped_by_time_limit": stopped is not None,
           "process_wall_s": round(wall, 2), "seeds": []}
    for s, seed_rows in sorted(per_seed.items()):
        t, step = first_reaching(seed_rows, GOALS[task])
        out["seeds"].append({"seed": s, "time_to_score_s": t, "step_to_score": step,
                             "final_score": seed_rows[-1]["eval_return_mean"],
                             "final_step": seed_rows[-1]["step"],
                             "evals": [[r["step"], round(r["eval_return_mean"], 2),
                                        r["wall_s"]] for r in seed_rows]})
    return out


def child_sb3(task: str, seed: int, eval_period: int, total_steps, time_limit: float) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    zoo = dict(ZOO[task])
    steps = total_steps or zoo.pop("n_timesteps")
    zoo.pop("n_timesteps", None)
    net_arch = zoo.pop("net_arch")
    eval_env = Monitor(gym.make(task))
    eval_env.reset(seed=10_000 + seed)
    book = {"eval_s": 0.0, "rows": [], "stopped": False}

    def evaluate(model, episodes):
        start = time.perf_counter()
        mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=episodes,
                                  deterministic=True)
        book["eval_s"] += time.perf_counter() - start
        book["rows"].append({"step": model.num_timesteps, "eval_return_mean": float(mean),
                             "wall_s": round(process_seconds() - book["eval_s"], 3),
                             "episodes": episodes})

    class Periodic(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_period == 0 and self.num_timesteps < steps:
                evaluate(self.model, SB3_EVAL_EPISODES)
            if time_limit and process_seconds() >= time_limit:
                book["stopped"] = True
                return False
            return True

    model = DQN("MlpPolicy", Monitor(gym.make(task)), policy_kwargs=dict(net_arch=net_arch),
                seed=seed, device="cpu", verbose=0, **zoo)
    model.learn(total_timesteps=steps, callback=Periodic())
    evaluate(model, FINAL_EPISODES)
    t, step = first_reaching(book["rows"], GOALS[task])
    return {"library": "stable-baselines3", "task": task, "total_steps": steps,
            "stopped_by_time_limit": book["stopped"],
            "torch_threads": torch.get_num_threads(),
            "process_wall_s": round(process_seconds(), 2),
            "eval_s_excluded": round(book["eval_s"], 2),
            "seeds": [{"seed": seed, "time_to_score_s": t, "step_to_score": step,
                       "final_score": book["rows"][-1]["eval_return_mean"],
                       "final_step": book["rows"][-1]["step"],
                       "evals": [[r["step"], round(r["eval_return_mean"], 2), r["wall_s"]]
                                 for r in book["rows"]]}]}


# ---------------------------------------------------------------- parent


def iqm(values) -> float:
    xs = sorted(values)
    cut = int(0.25 * len(xs))
    middle = xs[cut:len(xs) - cut]
    return sum(middle) / len(middle)


def bootstrap_iqm(values, reps: int = 2000, seed: int = 0):
    import random

    rng = random.Random(seed)
    stats = sorted(iqm(rng.choices(values, k=len(values))) for _ in range(reps))
    return [stats[int(0.025 * reps)], stats[int(0.975 * reps) - 1]]


def median(values):
    xs = sorted(values)
    n = len(xs)
    return xs[n // 2] if n % 2 else (xs[n // 2 - 1] + xs[n // 2]) / 2


def summarise(runs: list[dict], goal: float) -> dict:
    seeds = [s for run in runs for s in run["seeds"]]
    if not seeds:
        return {"error": "no results"}
    finals = [s["final_score"] for s in seeds]
    times = [s["time_to_score_s"] if s["time_to_score_s"] is not None else math.inf
             for s in seeds]
    med = median(times)
    return {"seeds": len(seeds), "final_scores": [round(x, 2) for x in finals],
            "final_iqm": round(iqm(finals), 2),
            "final_iqm_ci95": [round(x, 2) for x in bootstrap_iqm(finals)],
            "reached_goal": sum(t < math.inf for t in times),
            "times_to_score_s": [None if t == math.inf else round(t, 2) for t in times],
            "median_time_to_score_s": None if med == math.inf else round(med, 2),
            "processes": len(runs),
            "process_wall_s_total": round(sum(r["process_wall_s"] for r in runs), 2),
            "total_steps": runs[0]["total_steps"]}


def spawn(python: str, args: list[str], env=None) -> dict:
    start_load = load()
    proc = subprocess.run([python, os.path.abspath(__file__), *args], capture_output=True,
                          text=True, env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(MARK)]
    if proc.returncode != 0 or not lines:
        return {"error": f"exit {proc.returncode}: {proc.stderr.strip()[-1500:]}",
                "loadavg_start": start_load, "loadavg_end": load()}
    out = json.loads(lines[-1][len(MARK):])
    out.update(loadavg_start=start_load, loadavg_end=load())
    return out


def emit(obj: dict, sink) -> None:
    line = json.dumps(obj)
    print(line, flush=True)
    if sink is not None:
        sink.write(line + "\n")
        sink.flush()


def task_line(task: str, q_runs: list[dict], s_runs: list[dict], sb3_asked: bool,
              eval_period: int, start_load) -> dict:
    """The per-task summary of its children's run lines."""
    ok_q = [r for r in q_runs if "error" not in r]
    ok_s = [r for r in s_runs if "error" not in r]
    q = summarise(ok_q, GOALS[task]) if ok_q else {"error": "every run failed"}
    if ok_q:
        q.update(preset=ok_q[0]["preset"], preset_missing=ok_q[0]["preset_missing"],
                 loop=ok_q[0]["loop"],
                 stopped_by_time_limit=any(r["stopped_by_time_limit"] for r in ok_q))
    s = summarise(ok_s, GOALS[task]) if ok_s else (
        {"error": "every run failed"} if s_runs or sb3_asked else
        {"skipped": "no --peer-python"})
    if ok_s:
        s.update(stopped_by_time_limit=any(r["stopped_by_time_limit"] for r in ok_s),
                 torch_threads=ok_s[0]["torch_threads"],
                 eval_s_excluded=[r["eval_s_excluded"] for r in ok_s])
    qt, st = q.get("median_time_to_score_s"), s.get("median_time_to_score_s")
    return {"kind": "task", "task": task, "goal": GOALS[task],
            "zoo_budget": ZOO[task]["n_timesteps"], "eval_period": eval_period,
            "qlearn": q, "sb3": s,
            "ratio_sb3_over_qlearn": round(st / qt, 2) if qt and st else None,
            "cpu_count": os.cpu_count(), "loadavg_start": start_load,
            "loadavg_end": load()}


def summarise_file(path: str, eval_period: int) -> None:
    """Print the task lines again from the run lines of an --out-json file (e.g. of a
    session stopped before its last task line)."""
    runs = [json.loads(ln) for ln in open(path) if ln.strip()]
    runs = [r for r in runs if r.get("kind") == "run"]
    for task in dict.fromkeys(r["task"] for r in runs):
        q = [r for r in runs if r["task"] == task and r["library"] == "qlearn"]
        s = [r for r in runs if r["task"] == task and r["library"] != "qlearn"]
        print(json.dumps(task_line(task, q, s, bool(s), eval_period,
                                   q[0]["loadavg_start"] if q else load())), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(ZOO),
                        help=f"comma-separated, from {', '.join(ZOO)}")
    parser.add_argument("--seeds", type=int, default=10, help="qlearn seeds (vmapped)")
    parser.add_argument("--sb3-seeds", type=int, default=3,
                        help="SB3 seeds, one process each")
    parser.add_argument("--peer-python", default="",
                        help="python of a venv with stable-baselines3 (empty: skip SB3)")
    parser.add_argument("--qlearn-python", default=sys.executable)
    parser.add_argument("--qlearn-pythonpath", default="",
                        help="prepended to PYTHONPATH for qlearn's children (e.g. a folder "
                             "holding Box2D when qlearn's venv lacks gymnasium[box2d])")
    parser.add_argument("--eval-period", type=int, default=5_000,
                        help="env steps between greedy evaluations (both libraries)")
    parser.add_argument("--qlearn-steps", default="preset", choices=("preset", "zoo"),
                        help="qlearn's budget: its preset's total_steps or the zoo's")
    parser.add_argument("--time-limit", type=float, default=0.0,
                        help="stop each child's training once its process has run this "
                             "many wall seconds (SB3: then its final evaluation; qlearn: "
                             "after its current chunk); 0: none. Such runs say "
                             "stopped_by_time_limit")
    parser.add_argument("--host-seeds", type=int, default=0,
                        help="qlearn processes (one seed each) where qlearn runs one "
                             "seed per process: host-loop tasks, and every task with "
                             "--per-seed-processes (default: --seeds)")
    parser.add_argument("--per-seed-processes", action="store_true",
                        help="qlearn: one process per seed on every task (as on host-loop "
                             "tasks), so its time to score is one seed's, not that of "
                             "--seeds seeds vmapped in one process")
    parser.add_argument("--out-json", default="", help="also append the lines to this file")
    parser.add_argument("--summarise", default="", metavar="FILE",
                        help="only print the task lines from FILE's run lines")
    parser.add_argument("--child", choices=("qlearn", "sb3"), help=argparse.SUPPRESS)
    parser.add_argument("--task", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--total-steps", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child == "qlearn":
        print(MARK + json.dumps(child_qlearn(args.task, args.seeds, args.seed,
                                             args.eval_period, args.total_steps,
                                             args.time_limit)), flush=True)
        return
    if args.child == "sb3":
        print(MARK + json.dumps(child_sb3(args.task, args.seed, args.eval_period,
                                          args.total_steps, args.time_limit)), flush=True)
        return

    if args.summarise:
        summarise_file(args.summarise, args.eval_period)
        return
    tasks = [t for t in args.tasks.split(",") if t]
    for task in tasks:
        if task not in ZOO:
            parser.error(f"unknown task {task}; allowed: {', '.join(ZOO)}")
    sink = open(args.out_json, "a") if args.out_json else None
    common = ["--eval-period", str(args.eval_period), "--time-limit", str(args.time_limit)]
    q_env = dict(os.environ)
    if args.qlearn_pythonpath:
        q_env["PYTHONPATH"] = os.pathsep.join(
            p for p in (args.qlearn_pythonpath, q_env.get("PYTHONPATH", "")) if p)
    for task in tasks:
        start_load = load()
        budget = str(ZOO[task]["n_timesteps"]) if args.qlearn_steps == "zoo" else "0"
        if task in HOST_LOOP or args.per_seed_processes:
            jobs = [["--seeds", "1", "--seed", str(s)]
                    for s in range(args.host_seeds or args.seeds)]
        else:
            jobs = [["--seeds", str(args.seeds), "--seed", "0"]]
        q_runs = []
        for job in jobs:
            run = spawn(args.qlearn_python, ["--child", "qlearn", "--task", task,
                                             "--total-steps", budget, *job, *common],
                        env=q_env)
            emit({"kind": "run", "library": "qlearn", "task": task, **run}, sink)
            q_runs.append(run)
        s_runs = []
        if args.peer_python:
            for seed in range(args.sb3_seeds):
                run = spawn(args.peer_python, ["--child", "sb3", "--task", task,
                                               "--seed", str(seed), *common])
                emit({"kind": "run", "library": "stable-baselines3", "task": task, **run},
                     sink)
                s_runs.append(run)
        emit(task_line(task, q_runs, s_runs, bool(args.peer_python), args.eval_period,
                       start_load), sink)
    if sink is not None:
        sink.close()


if __name__ == "__main__":
    main()
