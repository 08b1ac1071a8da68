"""CartPole-v1 benchmarks; prints one JSON object per result line.

(a) ``--part cleanrl``: a 500k-step run with CleanRL's published CartPole settings (one env
    unless ``--num-envs`` says otherwise, buffer 10k, batch 128, constant lr 2.5e-4,
    target copy every 500 steps, learning starts 10k, one gradient step per 10 env steps,
    epsilon 1 -> 0.05 over 250k steps, MLP 120-84 without LayerNorm, max over the target
    network (no double Q), squared loss, no gradient clipping). Wall time includes compiling. If
    stable-baselines3 is importable, its DQN runs the same settings and the ratio is printed.
(b) ``--part solve``: time-to-solve with qlearn's defaults: seconds from process start until
    the greedy eval mean (the defaults' 20 episodes) first reaches >= 475, one process per seed, with
    an empty compilation cache (cold) and then a filled one (warm).
(c) ``--part compile``: what a cold start of the defaults compiles: the run's init and chunk
    programs lowered and compiled ``--repeats`` times in this process (no persistent
    cache), with the seconds of each and the size of the compiled program (HLO
    instructions, fusions, and the share of the integer ops threefry's hash is made of).
    Set JAX's own ``JAX_DEFAULT_PRNG_IMPL=rbg`` to see the RngBitGenerator's cost instead.

    python benchmarks/cartpole.py --part cleanrl
    python benchmarks/cartpole.py --part solve --seeds 10
    python benchmarks/cartpole.py --part compile --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

SOLVED = 475.0
# CleanRL's dqn.py / dqn_jax.py: plain Dense-ReLU network (no LayerNorm), a constant step
# size, the max over the target network (no double Q); qlearn's defaults differ on all three.
CLEANRL = dict(hidden_sizes=(120, 84), norm="none", learning_rate_decay=False, double_q=False,
               learning_rate=2.5e-4, gamma=0.99, batch_size=128,
               buffer_size=10_000, learning_starts=10_000, train_period=10,
               num_gradient_steps=1, target_update_period=500, tau=1.0, loss="squared",
               max_grad_norm=float("inf"), exploration="epsilon_greedy_mixture",
               epsilon_start=1.0, epsilon_end=0.05, epsilon_decay_steps=250_000)
CLEANRL_STEPS = 500_000


def part_cleanrl(seed: int, eval_period: int, num_envs: int) -> None:
    import qlearn

    start = time.perf_counter()
    result = qlearn.train(qlearn.DQNConfig(**CLEANRL), env="CartPole-v1", seeds=1, seed=seed,
                          total_steps=CLEANRL_STEPS, num_envs=num_envs,
                          eval_period=eval_period, num_eval_episodes=10)
    wall = time.perf_counter() - start
    final = result.metrics[-1]["eval_return_mean"]
    print(json.dumps({"benchmark": "cleanrl_settings_500k", "library": "qlearn", "seed": seed,
                      "num_envs": num_envs, "wall_s": round(wall, 2),
                      "final_eval_return": final,
                      "best_eval_return": max(r["eval_return_mean"] for r in result.metrics),
                      "env_steps_per_s": round(CLEANRL_STEPS / wall)}), flush=True)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print(json.dumps({"benchmark": "cleanrl_settings_500k", "library": "stable-baselines3",
                          "skipped": "not importable"}), flush=True)
        return
    sb3_wall, sb3_return = _sb3_cleanrl(seed)
    print(json.dumps({"benchmark": "cleanrl_settings_500k", "library": "stable-baselines3",
                      "seed": seed, "wall_s": round(sb3_wall, 2),
                      "final_eval_return": sb3_return,
                      "ratio_sb3_over_qlearn": round(sb3_wall / wall, 2)}), flush=True)


def _sb3_cleanrl(seed: int):
    import gymnasium as gym
    from stable_baselines3 import DQN
    from stable_baselines3.common.evaluation import evaluate_policy

    start = time.perf_counter()
    model = DQN("MlpPolicy", gym.make("CartPole-v1"), learning_rate=2.5e-4, buffer_size=10_000,
                learning_starts=10_000, batch_size=128, gamma=0.99, train_freq=10,
                gradient_steps=1, target_update_interval=500, exploration_fraction=0.5,
                exploration_initial_eps=1.0, exploration_final_eps=0.05,
                max_grad_norm=float("inf"), policy_kwargs=dict(net_arch=[120, 84]), seed=seed,
                device="cpu")
    model.learn(total_timesteps=CLEANRL_STEPS)
    wall = time.perf_counter() - start
    mean, _ = evaluate_policy(model, gym.make("CartPole-v1"), n_eval_episodes=10)
    return wall, float(mean)


def _solve_one(seed: int) -> None:
    """Run in a child process: train with defaults, report the first solving eval."""
    import qlearn
    from qlearn.api import enable_compilation_cache

    enable_compilation_cache()
    solved_at = {}

    def watch(rows):
        for row in rows:
            if row["eval_return_mean"] >= SOLVED and "wall_s" not in solved_at:
                solved_at.update(wall_s=row["wall_s"], step=row["step"])

    result = qlearn.train(env="CartPole-v1", seed=seed, on_chunk=watch)
    print(json.dumps({"seed": seed, "solved": bool(solved_at),
                      "time_to_solve_s": solved_at.get("wall_s"),
                      "steps_to_solve": solved_at.get("step"),
                      "final_eval_return": result.metrics[-1]["eval_return_mean"]}))


def part_solve(num_seeds: int) -> None:
    import statistics

    cache = tempfile.mkdtemp(prefix="qlearn-cache-")
    for phase in ("cold", "warm"):
        times, solved = [], 0
        for seed in range(num_seeds):
            if phase == "cold":  # a fresh, empty cache for every cold seed
                cache = tempfile.mkdtemp(prefix="qlearn-cache-")
            env = {**os.environ, "QLEARN_CACHE_DIR": cache}
            out = subprocess.run([sys.executable, __file__, "--child-seed", str(seed)],
                                 capture_output=True, text=True, env=env, check=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            row["phase"] = phase
            print(json.dumps(row), flush=True)
            solved += row["solved"]
            times.append(row["time_to_solve_s"] if row["solved"] else float("inf"))
        print(json.dumps({"benchmark": "time_to_solve_defaults", "phase": phase,
                          "seeds": num_seeds, "solved": solved,
                          "median_time_to_solve_s": statistics.median(times)}), flush=True)


def part_compile(repeats: int) -> None:
    import collections
    import re
    import statistics

    import jax
    import numpy as np

    from qlearn.core import seeding
    from qlearn.experiment.configs import make_configs
    from qlearn.loops.jax_native import make_trainer

    trainer = make_trainer(*make_configs(env="CartPole-v1"))
    hyperparams, seed = trainer.hyperparams, np.int32(0)
    # the trainer's own two programs, with its options (the init at the run-once level)
    programs = {"init": (trainer._init_program().jitted, (seed, hyperparams)),
                "chunk": (trainer._chunk_program().jitted,
                          (trainer.state_template(), hyperparams,
                           trainer._plan_arrays((0, 1, True))))}
    for name, (program, args) in programs.items():
        lower_s, compile_s = [], []
        for _ in range(repeats):
            jax.clear_caches()  # every repeat traces, lowers and compiles afresh
            start = time.perf_counter()
            lowered = program.trace(*args).lower()
            lower_s.append(time.perf_counter() - start)
            start = time.perf_counter()
            compiled = lowered.compile()
            compile_s.append(time.perf_counter() - start)
        ops = collections.Counter(re.findall(r"= \S+ ([a-z][\w-]*)\(", compiled.as_text()))
        hash_ops = sum(ops[op] for op in ("xor", "or", "shift-left", "shift-right-logical"))
        print(json.dumps({
            "benchmark": "compile_defaults", "program": name,
            "prng_impl": jax.config.jax_default_prng_impl,
            "straight_line_threefry": seeding.STRAIGHT_LINE_THREEFRY,
            "trace_lower_s": round(statistics.median(lower_s), 3),
            "compile_s": round(statistics.median(compile_s), 3),
            "compile_all_s": [round(t, 3) for t in compile_s],
            "hlo_instructions": sum(ops.values()), "fusions": ops["fusion"],
            "hash_op_share": round(hash_ops / max(1, sum(ops.values())), 3),
            "load_avg_1min": os.getloadavg()[0]}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("cleanrl", "solve", "compile", "all"), default="all")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-period", type=int, default=10_000)
    parser.add_argument("--num-envs", type=int, default=1,
                        help="parallel envs for the CleanRL-settings run (CleanRL uses 1)")
    parser.add_argument("--repeats", type=int, default=3, help="compiles per program (compile)")
    parser.add_argument("--child-seed", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_seed is not None:
        _solve_one(args.child_seed)
        return
    if args.part in ("cleanrl", "all"):
        part_cleanrl(args.seed, args.eval_period, args.num_envs)
    if args.part in ("solve", "all"):
        part_solve(args.seeds)
    if args.part in ("compile", "all"):
        part_compile(args.repeats)


if __name__ == "__main__":
    main()
