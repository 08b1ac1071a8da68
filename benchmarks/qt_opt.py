"""QT-Opt benchmarks on Pendulum-v1; prints one JSON line per result.

    python benchmarks/qt_opt.py --part online    # 5 vmapped seeds, 50k env steps each
    python benchmarks/qt_opt.py --part cem       # cost of the CEM inside one update
    python benchmarks/qt_opt.py --part offline   # 100k random transitions -> offline QT-Opt
    python benchmarks/qt_opt.py --part host      # Gymnasium's Pendulum-v1 on the host loop
    python benchmarks/qt_opt.py                  # all four

Targets (issue 7): greedy evaluation mean over 10 episodes >= -200 within 50k env steps
for at least 4 of 5 seeds; the CEM cost per update; offline, the learned policy's return
beside the behaviour (random) policy's. ``host`` runs the same defaults on Gymnasium's
Pendulum-v1 (any Gymnasium Box env takes this path), one seed per run, as the host loop
trains one seed at a time.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import qlearn
from qlearn import api
from qlearn.agents.qt_opt import QTOpt, QTOptConfig, hyperparams
from qlearn.replay import dataset
from qlearn.replay.uniform import Transition

ENV = "Pendulum-v1"
TARGET = -200.0


def _per_seed(rows: list[dict], num_seeds: int) -> list[dict]:
    """First step at which each seed's greedy eval reached TARGET, its final and best."""
    out = []
    for seed in range(num_seeds):
        mine = [r for r in rows if r["seed"] == seed]
        reached = [r["step"] for r in mine if r["eval_return_mean"] >= TARGET]
        out.append({"seed": seed, "first_step_at_target": int(reached[0]) if reached else None,
                    "final_eval": round(mine[-1]["eval_return_mean"], 1),
                    "best_eval": round(max(r["eval_return_mean"] for r in mine), 1)})
    return out


def online(seeds: int, steps: int) -> None:
    start = time.perf_counter()
    result = qlearn.train(QTOptConfig(), env=ENV, seeds=seeds, total_steps=steps,
                          eval_period=2_000, num_eval_episodes=10)
    wall = time.perf_counter() - start
    per_seed = _per_seed(result.metrics, seeds)
    print(json.dumps({
        "part": "online", "env": ENV, "seeds": seeds, "env_steps": steps,
        "config": "QTOptConfig() defaults, TrainConfig defaults (16 envs)",
        "seeds_reaching_target": sum(s["first_step_at_target"] is not None for s in per_seed),
        "seeds_final_at_target": sum(s["final_eval"] >= TARGET for s in per_seed),
        "wall_s": round(wall, 1), "per_seed": per_seed}), flush=True)


def host(seeds: int, steps: int) -> None:
    per_seed, walls = [], []
    for seed in range(seeds):
        start = time.perf_counter()
        result = qlearn.train(QTOptConfig(), env=ENV, loop="host", seed=seed,
                              total_steps=steps, eval_period=2_000, num_eval_episodes=10)
        walls.append(time.perf_counter() - start)
        per_seed.append(dict(_per_seed(result.metrics, 1)[0], seed=seed))
    print(json.dumps({
        "part": "host", "env": f"{ENV} (Gymnasium)", "loop": "host", "seeds": seeds,
        "env_steps": steps, "config": "QTOptConfig() defaults, TrainConfig defaults (16 envs)",
        "seeds_reaching_target": sum(s["first_step_at_target"] is not None for s in per_seed),
        "seeds_final_at_target": sum(s["final_eval"] >= TARGET for s in per_seed),
        "wall_s_per_seed": [round(w, 1) for w in walls], "per_seed": per_seed}), flush=True)


def _critic_macs(config: QTOptConfig, obs_size: int, action_size: int) -> int:
    sizes = [obs_size + action_size, *config.hidden_sizes, 1]
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def _time(fn, *args, repeats: int = 50) -> float:
    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats


def cem_cost() -> None:
    config = QTOptConfig()
    agent = QTOpt(config, low=[-2.0], high=[2.0])
    hp = hyperparams(config)
    key = jax.random.PRNGKey(0)
    state = agent.init(key, jnp.zeros(3), hp)
    n = config.batch_size
    obs = jax.random.normal(key, (n, 3))
    batch = Transition(obs=obs, action=jnp.zeros((n, 1)), reward=jnp.zeros(n),
                       discount=jnp.full(n, 0.99), next_obs=obs, action_prob=jnp.zeros(n),
                       last=jnp.zeros(n, bool))
    update_s = _time(jax.jit(agent.update), state, hp, batch)
    cem_s = _time(jax.jit(lambda p, o, k: agent.cem_argmax(p, o, k, hp)),
                  state.target_params, obs, key)
    macs = _critic_macs(config, 3, 1)
    evaluations = n * config.cem_num_samples * config.cem_num_iterations
    print(json.dumps({
        "part": "cem", "batch_size": n, "cem_samples": config.cem_num_samples,
        "cem_elites": config.cem_num_elites, "cem_iterations": config.cem_num_iterations,
        "critic_evaluations_per_update": evaluations,
        "cem_mflop_per_update": round(2 * macs * evaluations / 1e6, 1),
        "update_ms": round(update_s * 1e3, 2), "cem_ms": round(cem_s * 1e3, 2),
        "cem_fraction_of_update": round(cem_s / update_s, 2),
        "cem_gflop_per_s": round(2 * macs * evaluations / cem_s / 1e9, 1)}), flush=True)


def _episode_returns(arrays: dict, num_envs: int) -> np.ndarray:
    """Undiscounted returns of the complete episodes of a dataset (env-major order)."""
    rewards = arrays["reward"].reshape(-1, num_envs)
    last = arrays["last"].reshape(-1, num_envs)
    returns = []
    for env in range(num_envs):
        total = 0.0
        for r, end in zip(rewards[:, env], last[:, env]):
            total += float(r)
            if end:
                returns.append(total)
                total = 0.0
    return np.asarray(returns)


def offline(seeds: int, steps: int, transitions: int) -> None:
    folder = Path(tempfile.mkdtemp(prefix="qtopt-offline-"))
    start = time.perf_counter()
    path = api.collect(ENV, "random", transitions, out=folder / "random.npz", num_envs=16)
    collect_s = time.perf_counter() - start
    arrays, header = dataset.load(path)
    behaviour = _episode_returns(arrays, header["num_envs"])
    start = time.perf_counter()
    result = qlearn.train(QTOptConfig(), env=ENV, seeds=seeds, total_steps=steps,
                          eval_period=5_000, num_eval_episodes=10, offline=str(path))
    wall = time.perf_counter() - start
    per_seed = _per_seed(result.metrics, seeds)
    finals = [s["final_eval"] for s in per_seed]
    print(json.dumps({
        "part": "offline", "env": ENV, "dataset_transitions": transitions,
        "behaviour_policy": header["behaviour_policy"]["kind"],
        "behaviour_return_mean": round(float(behaviour.mean()), 1),
        "behaviour_return_std": round(float(behaviour.std()), 1),
        "behaviour_episodes": len(behaviour), "seeds": seeds,
        "gradient_steps": steps // QTOptConfig().train_period * QTOptConfig().num_gradient_steps,
        "learned_return_mean_over_seeds": round(float(np.mean(finals)), 1),
        "seeds_final_at_target": sum(f >= TARGET for f in finals),
        "collect_s": round(collect_s, 1), "train_wall_s": round(wall, 1),
        "per_seed": per_seed}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("all", "online", "cem", "offline", "host"), default="all")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--transitions", type=int, default=100_000)
    args = parser.parse_args()
    api.enable_compilation_cache()
    if args.part in ("all", "cem"):
        cem_cost()
    if args.part in ("all", "online"):
        online(args.seeds, args.steps)
    if args.part in ("all", "offline"):
        offline(args.seeds, args.steps, args.transitions)
    if args.part in ("all", "host"):
        host(args.seeds, args.steps)


if __name__ == "__main__":
    main()
