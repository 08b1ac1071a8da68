"""Does an n-step target help, and does correcting it for off-policy data pay?

For each environment: n = 1 (one-step Double DQN), and n in {3, 5} x corrections {none,
retrace, peng_q_lambda, tree_backup}, each over ``--seeds`` vmapped seeds. Prints one JSON
line per configuration (wall time, final return and area under the curve with IQM and 95%
bootstrap interval over seeds) and writes, per environment, ``table.md``/``table.csv``
and ``curves.png`` (greedy return and held-out max-Q over training) under ``--out``.

With qlearn's default greedy target policy, retrace and tree_backup give identical
targets (min(1, pi/mu) = pi when pi is greedy), so tree_backup is run only when
``--target-epsilon`` > 0 makes the target policy stochastic; n = 1 is the same for every
correction and is run once.

    python benchmarks/multistep.py --env CartPole-v1 --env Breakout-MinAtar --seeds 5

``--speed`` instead times the compiled run alone (compile excluded) for n = 1, 3, 5 with
each correction on CartPole, interleaving repeats so that a busy machine slows every
configuration alike, and prints each one's ratio to n = 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

CORRECTIONS = ("none", "retrace", "peng_q_lambda", "tree_backup")
# Settings per environment: qlearn's defaults as they were when the published tables
# were measured (before issue 15's sweep: no norm, a constant step size, lr 1e-2, target
# copy every 400 env steps) on CartPole; on Breakout-MinAtar the Figure 4 settings (an MLP
# on the flattened 10x10x4 frames) on the same base.
MEASURED_WITH = dict(norm="none", learning_rate_decay=False, learning_rate=1e-2,
                     target_update_period=400)
ENVS = {
    "CartPole-v1": dict(agent=dict(MEASURED_WITH), total_steps=100_000, eval_period=5_000),
    "Breakout-MinAtar": dict(agent=dict(MEASURED_WITH, learning_rate=1e-3,
                                        buffer_size=100_000, epsilon_decay_steps=100_000),
                             total_steps=400_000, eval_period=10_000),
}


def configurations(target_epsilon: float):
    yield "n=1", dict(n_step=1)
    for n in (3, 5):
        for correction in CORRECTIONS:
            if correction == "tree_backup" and target_epsilon == 0:
                continue  # identical to retrace for a greedy target policy
            yield f"n={n} {correction}", dict(n_step=n, multi_step_correction=correction)


def speed(repeats: int = 3) -> None:
    import jax

    import qlearn
    from qlearn.loops.jax_native import TrainConfig, make_trainer

    runs = {}
    for label, overrides in [("n=1", dict(n_step=1))] + [
            (f"n={n} {c}", dict(n_step=n, multi_step_correction=c))
            for n in (3, 5) for c in ("none", "retrace")]:
        trainer = make_trainer(dataclasses.replace(qlearn.DQNConfig(), **overrides),
                             TrainConfig(total_steps=100_000, eval_period=100_000))
        runs[label] = jax.jit(trainer)
        jax.block_until_ready(runs[label](jax.random.PRNGKey(0)))  # compile
    times = {label: [] for label in runs}
    for i in range(repeats):
        for label, run in runs.items():
            start = time.perf_counter()
            jax.block_until_ready(run(jax.random.PRNGKey(i + 1)))
            times[label].append(time.perf_counter() - start)
    base = min(times["n=1"])
    for label, values in times.items():
        print(json.dumps({"benchmark": "multistep_speed", "env": "CartPole-v1",
                          "configuration": label, "env_steps": 100_000,
                          "run_s_min": round(min(values), 2),
                          "ratio_to_n1": round(min(values) / base, 2)}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", action="append", choices=sorted(ENVS))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--td-lambda", type=float, default=0.9)
    parser.add_argument("--target-epsilon", type=float, default=0.0)
    parser.add_argument("--total-steps", type=int, default=None, help="override per env")
    parser.add_argument("--out", type=Path, default=Path("runs/benchmark-multistep"))
    parser.add_argument("--speed", action="store_true", help="time n = 1, 3, 5 only")
    args = parser.parse_args()
    if args.speed:
        speed()
        return

    import qlearn
    from qlearn.experiment.compare import figure_return_and_q, summarise, write_table

    for env in args.env or ["CartPole-v1"]:
        settings = ENVS[env]
        base = dataclasses.replace(qlearn.DQNConfig(), **settings["agent"],
                                   td_lambda=args.td_lambda,
                                   target_epsilon=args.target_epsilon)
        total_steps = args.total_steps or settings["total_steps"]
        folder = args.out / env
        folder.mkdir(parents=True, exist_ok=True)
        runs = {}
        for label, overrides in configurations(args.target_epsilon):
            start = time.perf_counter()
            result = qlearn.train(dataclasses.replace(base, **overrides), env=env,
                                  seeds=args.seeds, total_steps=total_steps,
                                  eval_period=min(settings["eval_period"], total_steps),
                                  num_eval_episodes=10)
            wall = time.perf_counter() - start
            runs[label] = result.metrics
            row = summarise({label: result.metrics})[0]
            print(json.dumps({"benchmark": "multistep", "env": env, "configuration": label,
                              "seeds": args.seeds, "total_steps": total_steps,
                              "td_lambda": args.td_lambda,
                              "target_epsilon": args.target_epsilon, "wall_s": round(wall, 1),
                              **{k: round(v, 2) for k, v in row.items()
                                 if k.startswith(("final_return", "auc_return"))}}),
                  flush=True)
        (folder / "metrics.json").write_text(json.dumps(runs))  # to redraw the figure
        print(write_table(summarise(runs), folder), flush=True)
        figure_return_and_q(runs, folder / "curves.png",
                            legend_title=f"{env}, {total_steps // 1000}k env steps: n-step "
                            f"target, correction (lambda {args.td_lambda:g})")


if __name__ == "__main__":
    main()
