"""The sweeps that chose DQN's defaults (CartPole-v1) and its classic-control presets; one
JSON object per line and a Markdown table at the end.

Each candidate is a set of changes to a base config (``TASKS[env]["base"]``: for CartPole
the defaults before its sweep, for the others qlearn's defaults with the RL Zoo's
exploration), run for the task's env steps with its seeds vmapped in one program (a
fresh process each), 20 greedy evaluation episodes every ``eval_period`` steps. A
candidate is judged on the END of the run, as issue 15 asks: how many seeds' final
evaluation reaches the goal (CartPole: >= 475 in 19 of 20 seeds, and the last five
evaluations averaging >= 450 in 18 of 20; Acrobot-v1: >= -80, the RL Zoo's score, in 8
of 10 seeds; MountainCar-v0: >= -110 in 8 of 10). Each line also gives, per seed, the
first evaluation's step at which the goal was reached (``first_reached_step``, None if
never): how soon a candidate gets there, which the time to solve depends on.

    python benchmarks/defaults.py                        # CartPole, every candidate
    python benchmarks/defaults.py --only 0,5             # some of them (indices)
    python benchmarks/defaults.py --env Acrobot-v1 --seed 1000 --only 3
    python benchmarks/defaults.py --algo qr_dqn          # QR-DQN's CartPole candidates

With ``--algo qr_dqn``, ``iqn`` or ``pqn`` the candidates are changes to that algorithm's
own defaults (its config class, and its registry row's run settings: PQN's 32 envs and
500k env steps), judged as DQN's on CartPole-v1.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

# CartPole-v1: the defaults before its sweep (lr 1e-2 constant, no norm, target copy every
# 400 env steps, epsilon 1 -> 0.05 over 40k env steps, learning from 2,048; squared loss,
# buffer 20k, one update per 16 env steps, 16 envs as today); each candidate changes some
# of them.
BEFORE = dict(learning_rate=1e-2, learning_rate_decay=False, norm="none",
              target_update_period=400, epsilon_decay_steps=40_000, learning_starts=2_048)
DEFAULTS = dict(BEFORE, learning_rate_decay=True, norm="layer_norm", learning_rate=5e-3,
                target_update_period=200)  # candidate 10: the defaults in sessions 4-13
CARTPOLE = [
    dict(BEFORE),
    dict(BEFORE, loss="huber"),
    dict(BEFORE, buffer_size=50_000, target_update_period=1_000),
    dict(BEFORE, learning_rate_decay=True),
    dict(BEFORE, learning_rate_decay=True, norm="layer_norm"),
    dict(BEFORE, learning_rate_decay=True, norm="layer_norm", buffer_size=50_000,
         target_update_period=1_000),
    dict(BEFORE, learning_rate_decay=True, norm="layer_norm", learning_rate=5e-3),
    dict(BEFORE, learning_rate_decay=True, norm="layer_norm", learning_rate=5e-3,
         buffer_size=50_000),
    dict(BEFORE, learning_rate_decay=True, norm="layer_norm", learning_rate=2.5e-3,
         train_period=8),
    dict(BEFORE, learning_rate_decay=True, norm="layer_norm", learning_rate=5e-3,
         buffer_size=10_000),
    dict(DEFAULTS),  # chosen then: the defaults in sessions 4-13
    dict(DEFAULTS, buffer_size=10_000),
    # the defaults with shorter exploration and/or more updates: solved in fewer steps?
    dict(DEFAULTS, epsilon_decay_steps=20_000),
    dict(DEFAULTS, train_period=8),
    dict(DEFAULTS, train_period=8, epsilon_decay_steps=20_000),
    dict(DEFAULTS, epsilon_decay_steps=20_000, learning_starts=1_000),
    dict(DEFAULTS, train_period=8, epsilon_decay_steps=20_000, learning_rate=2.5e-3),
    dict(DEFAULTS, epsilon_decay_steps=10_000),
    dict(DEFAULTS, epsilon_decay_steps=5_000),
    dict(DEFAULTS, epsilon_decay_steps=10_000, learning_starts=1_000),  # the defaults now
]
# Acrobot-v1: qlearn's defaults with the RL Zoo's exploration (epsilon 1 -> 0.1 over the
# first 12% of the 100k steps); the zoo's network is 256-256.
# Learning starts at 2,048 env steps, the defaults' value when these sweeps ran.
ZOO_EXPLORATION = dict(epsilon_decay_steps=12_000, epsilon_end=0.1, learning_starts=2_048)
ACROBOT = [
    dict(ZOO_EXPLORATION),
    dict(ZOO_EXPLORATION, train_period=4),
    dict(ZOO_EXPLORATION, train_period=8),
    dict(ZOO_EXPLORATION, train_period=8, hidden_sizes=(256, 256)),
    dict(ZOO_EXPLORATION, train_period=4, hidden_sizes=(256, 256),
         learning_rate=1e-3),  # the acrobot preset until candidate 12
    dict(ZOO_EXPLORATION, train_period=4, learning_rate=1e-3),
    dict(ZOO_EXPLORATION, train_period=4, target_update_period=500),
    dict(ZOO_EXPLORATION, n_step=3),
    dict(ZOO_EXPLORATION, train_period=4, n_step=3),
    dict(ZOO_EXPLORATION, train_period=4, loss="huber", epsilon_end=0.01),
    dict(ZOO_EXPLORATION, train_period=4, hidden_sizes=(256, 256), learning_rate=1e-3,
         exploration="ez_greedy"),
    # candidate 4 with the zoo's replay size (50k), or with an update per 2 env steps
    dict(ZOO_EXPLORATION, train_period=4, hidden_sizes=(256, 256), learning_rate=1e-3,
         buffer_size=50_000),
    dict(ZOO_EXPLORATION, train_period=2, hidden_sizes=(256, 256),
         learning_rate=1e-3),  # chosen: the acrobot preset since 2026-12-17
    # cheaper updates, for the time to the zoo's score (issue 15, item 4)
    dict(ZOO_EXPLORATION, train_period=2, hidden_sizes=(128, 128), learning_rate=1e-3),
    dict(ZOO_EXPLORATION, train_period=2, learning_rate=1e-3),
    dict(ZOO_EXPLORATION, train_period=1, hidden_sizes=(64, 64), learning_rate=1e-3),
    dict(ZOO_EXPLORATION, train_period=1, hidden_sizes=(128, 128), learning_rate=1e-3),
]
# MountainCar-v0: qlearn's defaults with the zoo's gamma (0.98) and exploration (epsilon
# 1 -> 0.07 over the first 20% of the 120k steps); candidate 14 (epsilon-z-greedy) is the
# mountaincar preset, 10 of 10 on each of three seed sets (docs/benchmarks.md).
ZOO_MOUNTAINCAR = dict(gamma=0.98, epsilon_decay_steps=24_000, epsilon_end=0.07,
                       learning_starts=2_048)
MOUNTAINCAR = [
    dict(ZOO_MOUNTAINCAR),
    dict(ZOO_MOUNTAINCAR, train_period=4),
    dict(ZOO_MOUNTAINCAR, train_period=8, hidden_sizes=(256, 256)),
    dict(ZOO_MOUNTAINCAR, train_period=4, buffer_size=10_000, target_update_period=600,
         learning_rate=4e-3),
    dict(ZOO_MOUNTAINCAR, gamma=0.99, train_period=4, n_step=3),
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=3),
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=5),
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=3, epsilon_decay_steps=48_000),
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=5, epsilon_start=0.5),
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=3, epsilon_start=0.5),
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=5, epsilon_start=0.3),  # the preset
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=5, epsilon_start=0.2),
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=5, epsilon_start=0.3,
         prioritized_replay=True),
    dict(ZOO_MOUNTAINCAR, train_period=2, n_step=5, epsilon_start=0.3),
    # epsilon-z-greedy (Dabney et al. 2021): the random choices are actions held for
    # zeta(2)-distributed durations (at most 100 steps)
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=5, epsilon_start=0.3,
         exploration="ez_greedy"),  # the preset
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=5, exploration="ez_greedy"),
    dict(ZOO_MOUNTAINCAR, train_period=4, n_step=3, exploration="ez_greedy"),
]
# IQN's defaults: lr 2.5e-3 and a Polyak target (tau 0.1 after each update, one per 16
# env steps). Candidates 1-6 change its earlier defaults, which copied the target every
# 200 env steps (candidate 7); candidate 1 is also DQN's step size, its first defaults.
IQN_HARD_COPY = dict(target_update_period=200, tau=1.0)
IQN_CANDIDATES = [
    dict(), dict(IQN_HARD_COPY, learning_rate=5e-3),
    dict(IQN_HARD_COPY, num_tau_samples=32, num_tau_prime_samples=32),
    dict(IQN_HARD_COPY, target_update_period=400),
    dict(IQN_HARD_COPY, num_quantile_samples=32),  # K: the paper's fractions for acting
    dict(IQN_HARD_COPY, learning_rate=1.25e-3),
    dict(IQN_HARD_COPY, buffer_size=50_000),  # a longer memory
    dict(IQN_HARD_COPY),
    dict(target_update_period=16, tau=0.05),  # a slower Polyak target
]
# The other algorithms' CartPole candidates: changes to their config classes' defaults
# (QR-DQN: DQN's CartPole defaults; IQN: above; PQN: purejaxql's pqn_cartpole.yaml, with
# its row's run settings, 32 envs and 500k env steps). Candidate 0 is the defaults
# themselves.
OTHER_CANDIDATES = {
    "pqn": [dict(), dict(learning_rate=2.5e-4), dict(epsilon_end=0.05)],
    "qr_dqn": [dict(), dict(learning_rate=2.5e-3), dict(num_quantiles=21),
               dict(target_update_period=400)],
    "iqn": IQN_CANDIDATES,
}
TASKS = {
    "CartPole-v1": dict(base=BEFORE, candidates=CARTPOLE, seeds=20, steps=100_000,
                        eval_period=2_000, goal=475.0, last5_goal=450.0),
    "Acrobot-v1": dict(base=ZOO_EXPLORATION, candidates=ACROBOT, seeds=10, steps=100_000,
                       eval_period=10_000, goal=-80.0, last5_goal=None),
    "MountainCar-v0": dict(base=ZOO_MOUNTAINCAR, candidates=MOUNTAINCAR, seeds=10,
                           steps=120_000, eval_period=10_000, goal=-110.0, last5_goal=None),
}


def judge(metrics: list[dict], goal: float, last5_goal) -> dict:
    """Per seed: the final evaluation and the mean of the last five; counts over seeds."""
    import numpy as np

    final, last5, first = [], [], []
    for seed in sorted({row["seed"] for row in metrics}):
        rows = [row for row in metrics
                if row["seed"] == seed and row["eval_return_mean"] == row["eval_return_mean"]]
        evals = [row["eval_return_mean"] for row in rows]
        final.append(evals[-1])
        last5.append(float(np.mean(evals[-5:])))
        first.append(next((row["step"] for row in rows if row["eval_return_mean"] >= goal),
                          None))
    final, last5 = np.asarray(final), np.asarray(last5)
    out = dict(final_reached=int((final >= goal).sum()), seeds=len(final),
               final_median=float(np.median(final)), final_min=float(final.min()),
               final=[round(float(x), 1) for x in final], first_reached_step=first)
    if last5_goal is not None:
        out.update(last5_reached=int((last5 >= last5_goal).sum()), last5_min=float(last5.min()))
    return out


def candidates(env: str, algo: str) -> list[dict]:
    """The candidate changes of ``env``'s task for ``algo``."""
    return TASKS[env]["candidates"] if algo == "dqn" else OTHER_CANDIDATES[algo]


def child(env: str, index: int, seed: int, algo: str = "dqn") -> None:
    start = time.perf_counter()
    import qlearn
    from qlearn.agents.algorithms import config_class

    task = TASKS[env]
    changes = candidates(env, algo)[index]
    own = qlearn.ALGORITHMS[algo].train_defaults  # the algorithm's run settings, if any
    steps = own.get("total_steps", task["steps"])
    result = qlearn.train(config_class(algo)(**changes), env=env, seeds=task["seeds"],
                          total_steps=steps, eval_period=own.get("eval_period",
                                                                 task["eval_period"]),
                          num_eval_episodes=20, seed=seed, out=None)
    print(json.dumps(dict(env=env, algo=algo, candidate=index, changes=changes, seed=seed,
                          **judge(result.metrics, task["goal"], task["last5_goal"]),
                          wall_s=round(time.perf_counter() - start, 1),
                          load=round(os.getloadavg()[0], 1))), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPole-v1", choices=sorted(TASKS))
    parser.add_argument("--only", default="", help="comma-separated candidate indices")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the task's seeds")
    parser.add_argument("--algo", default="dqn", choices=["dqn", *OTHER_CANDIDATES],
                        help="whose defaults the candidates change (CartPole-v1 only for "
                             "qr_dqn and iqn)")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.algo != "dqn" and args.env != "CartPole-v1":
        parser.error(f"--algo {args.algo} has CartPole-v1 candidates only")
    if args.child is not None:
        return child(args.env, args.child, args.seed, args.algo)
    task = TASKS[args.env]
    chosen = ([int(i) for i in args.only.split(",")] if args.only
              else range(len(candidates(args.env, args.algo))))
    base = task["base"] if args.algo == "dqn" else {}
    rows = []
    for index in chosen:
        done = subprocess.run([sys.executable, __file__, "--env", args.env, "--child",
                               str(index), "--seed", str(args.seed), "--algo", args.algo],
                              capture_output=True, text=True)
        if done.returncode != 0:
            print(json.dumps(dict(candidate=index, error=done.stderr.strip()[-300:])))
            continue
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    goal, last5 = task["goal"], task["last5_goal"]
    print(f"\n| changes to the base | final >= {goal:g} |"
          + (f" last 5 >= {last5:g} |" if last5 is not None else "") + " final median |")
    print("| --- | --- |" + (" --- |" if last5 is not None else "") + " --- |")
    for row in rows:
        changes = {k: v for k, v in row["changes"].items() if base.get(k) != v}
        print(f"| {changes or 'none'} | {row['final_reached']}/{row['seeds']} |"
              + (f" {row['last5_reached']}/{row['seeds']} |" if last5 is not None else "")
              + f" {row['final_median']:.0f} |")


if __name__ == "__main__":
    main()
