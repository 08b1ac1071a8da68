"""The sweep that chose DQN's defaults on CartPole-v1; prints one JSON object per line and
a Markdown table at the end.

Each candidate is a set of changes to DQNConfig's defaults, run for the default 100k env
steps with 20 seeds vmapped in one program (a fresh process each), 20 greedy evaluation
episodes every 2,000 steps. A candidate is judged on the END of the run, as issue 15
asks: how many seeds' final evaluation is >= 475, and how many seeds' last five
evaluations average >= 450 (goals: 19 and 18 of 20).

    python benchmarks/defaults.py                  # every candidate
    python benchmarks/defaults.py --only 0,5       # some of them (indices of CANDIDATES)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

SEEDS = 20
STEPS = 100_000

# The defaults before this sweep (lr 1e-2 constant, no norm, target copy every 400 env
# steps; squared loss, buffer 20k, one update per 16 env steps, 16 envs as today); each
# candidate changes some of them.
BEFORE = dict(learning_rate=1e-2, learning_rate_decay=False, norm="none",
              target_update_period=400)
CANDIDATES = [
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
    dict(BEFORE, learning_rate_decay=True, norm="layer_norm", learning_rate=5e-3,
         target_update_period=200),  # chosen: the defaults since this sweep
    dict(BEFORE, learning_rate_decay=True, norm="layer_norm", learning_rate=5e-3,
         buffer_size=10_000, target_update_period=200),
]


def judge(metrics: list[dict]) -> dict:
    """Per seed: the final evaluation and the mean of the last five; counts over seeds."""
    import numpy as np

    final, last5 = [], []
    for seed in sorted({row["seed"] for row in metrics}):
        evals = [row["eval_return_mean"] for row in metrics
                 if row["seed"] == seed and row["eval_return_mean"] == row["eval_return_mean"]]
        final.append(evals[-1])
        last5.append(float(np.mean(evals[-5:])))
    final, last5 = np.asarray(final), np.asarray(last5)
    return dict(final_ge_475=int((final >= 475).sum()), last5_ge_450=int((last5 >= 450).sum()),
                seeds=len(final), final_median=float(np.median(final)),
                final_min=float(final.min()), last5_min=float(last5.min()))


def child(index: int, seed: int) -> None:
    start = time.perf_counter()
    import qlearn

    changes = CANDIDATES[index]
    result = qlearn.train(qlearn.DQNConfig(**changes), env="CartPole-v1", seeds=SEEDS,
                          total_steps=STEPS, num_eval_episodes=20, seed=seed, out=None)
    print(json.dumps(dict(candidate=index, changes=changes, seed=seed, **judge(result.metrics),
                          wall_s=round(time.perf_counter() - start, 1),
                          load=round(os.getloadavg()[0], 1))), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="comma-separated candidate indices")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the 20 seeds")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        return child(args.child, args.seed)
    chosen = [int(i) for i in args.only.split(",")] if args.only else range(len(CANDIDATES))
    rows = []
    for index in chosen:
        done = subprocess.run([sys.executable, __file__, "--child", str(index),
                               "--seed", str(args.seed)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            print(json.dumps(dict(candidate=index, error=done.stderr.strip()[-300:])))
            continue
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    print("\n| changes to the old defaults | final >= 475 | last 5 >= 450 | final median |")
    print("| --- | --- | --- | --- |")
    for row in rows:
        changes = {k: v for k, v in row["changes"].items() if BEFORE.get(k) != v}
        print(f"| {changes or 'none'} | {row['final_ge_475']}/{row['seeds']} | "
              f"{row['last5_ge_450']}/{row['seeds']} | {row['final_median']:.0f} |")


if __name__ == "__main__":
    main()
