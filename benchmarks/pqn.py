"""PQN on CartPole-v1 beside purejaxql's pqn_gymnax.py; prints one JSON object per line.

Every timed run is a fresh process, started back to back, and its wall time is measured
by this parent from process start to exit (interpreter start, imports, compiling,
training, evaluation, saving all included).

(a) ``qlearn``: qlearn PQN with its defaults (= purejaxql's pqn_cartpole.yaml: 32 envs x
    64 steps, 4 epochs x 16 minibatches, LayerNorm 256-256, RAdam lr 1e-4 decaying,
    lambda 0.95), purejaxql's update count (500k // 2048 = 244 updates = 499,712 env
    steps), 10 seeds vmapped in one program, no compilation cache (QLEARN_CACHE_DIR="");
    one greedy evaluation of 20 episodes per seed, at the end.
(b) ``purejaxql``: their pqn_gymnax.py +alg=pqn_cartpole NUM_SEEDS=10, run unmodified from
    the scratch folder ``--peer-dir`` with ``--peer-python`` through
    ``benchmarks/peer_shims/gymnax_5tuple.py`` (the gymnax 1.x step API shim). Their
    printed "Took X seconds" is reported beside the wall time; their saved parameters
    (SAVE_PATH) are then evaluated greedily, 20 episodes per seed, on gymnax CartPole-v1
    in a separate process (not timed), with their own QNetwork class.
(c) ``solve``: time-to-solve, seconds from process start to the first greedy evaluation
    (10 episodes) with mean >= 475: qlearn PQN with ``PQN_SOLVE`` vs qlearn DQN defaults,
    one process per seed, warm compilation cache (one untimed warm-up process per
    algorithm fills a fresh cache first). A run stops at its first solving evaluation.

    python benchmarks/pqn.py --peer-dir /tmp/peers/purejaxql \
        --peer-python /tmp/peer-venv/bin/python --rounds 2
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SOLVED = 475.0
UPDATE_STEPS = 32 * 64  # purejaxql's NUM_ENVS x NUM_STEPS
STEPS = (500_000 // UPDATE_STEPS) * UPDATE_STEPS  # their NUM_UPDATES = 244 -> 499,712
NUM_SEEDS = 10
NUM_EVAL_EPISODES = 20
SHIM = Path(__file__).resolve().parent / "peer_shims" / "gymnax_5tuple.py"

# (c): the PQN setting for time-to-solve on a CPU, and the run length and eval period of
# both algorithms there (the DQN run is its defaults apart from eval_period).
# Picked from four 3-seed tries on this 2-core CPU (all solved in 15k-55k steps): 32 envs x
# 32 steps, 2 epochs x 8 minibatches, LayerNorm 128-128, lr 1e-3 decaying over 100k steps.
PQN_SOLVE = dict(num_envs=32, rollout_steps=32, num_minibatches=8, num_epochs=2,
                 hidden_sizes=(128, 128), learning_rate=1e-3, epsilon_decay_steps=20_000,
                 total_steps=100_000)
SOLVE_EVAL_PERIOD = 5_000


def emit(row: dict) -> None:
    print(json.dumps(row), flush=True)


# ---------------------------------------------------------------- children (fresh processes)

def child_qlearn_pqn() -> None:
    """(a), in its own process: train 10 vmapped seeds, print the final evaluation."""
    import qlearn
    from qlearn.agents.pqn import PQNConfig

    start = time.perf_counter()
    result = qlearn.train(PQNConfig(), env="CartPole-v1", num_envs=32, seeds=NUM_SEEDS,
                          seed=0, total_steps=STEPS, eval_period=STEPS,
                          num_eval_episodes=NUM_EVAL_EPISODES)
    train_s = time.perf_counter() - start
    last = max(row["step"] for row in result.metrics)
    final = sorted((row for row in result.metrics if row["step"] == last),
                   key=lambda row: row["seed"])
    print(json.dumps({"train_call_s": round(train_s, 2), "env_steps": last,
                      "returns": [row["eval_return_mean"] for row in final]}))


class _Solved(Exception):
    pass


def child_solve(algo: str, seed: int, launch: float) -> None:
    """(c), in its own process: train one seed, stop at the first solving evaluation."""
    import qlearn
    from qlearn.agents.pqn import PQNConfig
    from qlearn.api import enable_compilation_cache

    enable_compilation_cache()  # the folder is $QLEARN_CACHE_DIR, set by the parent
    seen = {"last_step": None, "last_return": None}

    def watch(rows):
        for row in rows:
            seen.update(last_step=row["step"], last_return=row["eval_return_mean"])
            if row["eval_return_mean"] >= SOLVED:
                raise _Solved(time.time() - launch, row["step"])

    if algo == "pqn":
        options = dict(PQN_SOLVE)
        config = PQNConfig(**{k: v for k, v in options.items()
                              if k not in ("num_envs", "total_steps")})
        train_options = dict(num_envs=options["num_envs"], total_steps=options["total_steps"])
    else:
        config, train_options = None, {}
    out = {"algo": algo, "seed": seed}
    try:
        qlearn.train(config, env="CartPole-v1", seed=seed, eval_period=SOLVE_EVAL_PERIOD,
                     num_eval_episodes=10, on_chunk=watch, **train_options)
        out.update(solved=False, time_to_solve_s=None, steps_to_solve=None,
                   last_step=seen["last_step"], last_eval_return=seen["last_return"])
    except _Solved as solved:
        seconds, step = solved.args
        out.update(solved=True, time_to_solve_s=round(seconds, 2), steps_to_solve=step)
    print(json.dumps(out))


def greedy_returns(network, variables, env, env_params, key, episodes: int):
    """Undiscounted returns [episodes] of greedy episodes of a purejaxql QNetwork (Flax,
    ``train=False``) on a gymnax 1.x env, each to its end or the env's step limit. Runs
    under the peer venv (benchmarks/pqn_minatar.py uses it too)."""
    import jax
    import jax.numpy as jnp

    def episode(key):
        key, reset_key = jax.random.split(key)
        obs, state = env.reset(reset_key, env_params)

        def step(carry, _):
            obs, state, key, total, alive = carry
            key, step_key = jax.random.split(key)
            action = jnp.argmax(network.apply(variables, obs[None], train=False)[0])
            obs, state, reward, terminated, truncated, _ = env.step(step_key, state, action,
                                                                    env_params)
            return (obs, state, key, total + reward * alive,
                    alive & ~(terminated | truncated)), None

        carry = (obs, state, key, jnp.float32(0.0), jnp.bool_(True))
        return jax.lax.scan(step, carry, None, env_params.max_steps_in_episode)[0][3]

    return jax.vmap(episode)(jax.random.split(key, episodes))


def child_peer_eval(peer_dir: str, models: str, episodes: int) -> None:
    """Runs under the peer venv: greedy returns of purejaxql's saved parameters."""
    sys.path.insert(0, peer_dir)
    import gymnax
    import jax
    import jax.numpy as jnp
    from purejaxql.pqn_gymnax import QNetwork  # their network class, their file
    from purejaxql.utils.save_load import load_params
    from omegaconf import OmegaConf

    files = sorted(Path(models).glob("*_vmap*.safetensors"),
                   key=lambda p: int(re.search(r"_vmap(\d+)\.", p.name).group(1)))
    config = OmegaConf.load(next(Path(models).glob("*_config.yaml")))
    env, env_params = gymnax.make("CartPole-v1")  # gymnax 1.x: step returns 6 values
    network = QNetwork(action_dim=env.action_space(env_params).n,
                       hidden_size=config.get("HIDDEN_SIZE", 128),
                       num_layers=config.get("NUM_LAYERS", 2),
                       norm_type=config["NORM_TYPE"],
                       norm_input=config.get("NORM_INPUT", False))
    init = network.init(jax.random.PRNGKey(0),
                        jnp.zeros((1, *env.observation_space(env_params).shape)), train=False)
    returns = jax.jit(lambda params, key: greedy_returns(
        network, {"params": params, "batch_stats": init["batch_stats"]}, env, env_params,
        key, episodes))

    out = []
    for i, path in enumerate(files):
        params = load_params(path)
        out.append(float(returns(params, jax.random.PRNGKey(10_000 + i)).mean()))
    print(json.dumps({"returns": out, "files": len(files)}))


# ---------------------------------------------------------------- parent: timed runs

def _last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def run_qlearn(round_index: int) -> float | None:
    env = {**os.environ, "QLEARN_CACHE_DIR": ""}
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, __file__, "--child", "qlearn-pqn"],
                          capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        emit({"benchmark": "pqn_cartpole_500k", "library": "qlearn", "round": round_index,
              "error": proc.stderr.strip().splitlines()[-1:]})
        return None
    got = _last_json(proc.stdout)
    returns = got["returns"]
    emit({"benchmark": "pqn_cartpole_500k", "library": "qlearn", "round": round_index,
          "seeds": NUM_SEEDS, "env_steps": got["env_steps"], "compilation_cache": False,
          "wall_s": round(wall, 2), "train_call_s": got["train_call_s"],
          "final_greedy_return": returns, "eval_episodes": NUM_EVAL_EPISODES,
          "seeds_solved": sum(r >= SOLVED for r in returns),
          "mean_return": round(statistics.fmean(returns), 2)})
    return wall


def run_purejaxql(round_index: int, peer_dir: str, peer_python: str,
                  save_root: str) -> float | None:
    save = Path(save_root) / f"round{round_index}"
    env = {**os.environ, "PYTHONPATH": peer_dir, "WANDB_MODE": "disabled"}
    command = [peer_python, str(SHIM), "purejaxql/pqn_gymnax.py", "+alg=pqn_cartpole",
               f"NUM_SEEDS={NUM_SEEDS}", f"SAVE_PATH={save}"]
    start = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, env=env, cwd=peer_dir)
    wall = time.perf_counter() - start
    took = re.search(r"Took ([0-9.]+) seconds", proc.stdout)
    if proc.returncode != 0 or took is None:
        emit({"benchmark": "pqn_cartpole_500k", "library": "purejaxql", "round": round_index,
              "rc": proc.returncode, "error": (proc.stderr or proc.stdout).strip()[-800:]})
        return None
    models = save / "CartPole-v1"
    evaluation = subprocess.run([peer_python, __file__, "--child", "peer-eval",
                                 "--peer-dir", peer_dir, "--models", str(models)],
                                capture_output=True, text=True, env=env)
    row = {"benchmark": "pqn_cartpole_500k", "library": "purejaxql", "round": round_index,
           "seeds": NUM_SEEDS, "env_steps": STEPS, "command": " ".join(command[1:]),
           "wall_s": round(wall, 2), "took_s": round(float(took.group(1)), 2)}
    if evaluation.returncode != 0:
        row["eval_error"] = evaluation.stderr.strip()[-800:]
    else:
        returns = _last_json(evaluation.stdout)["returns"]
        row.update(final_greedy_return=returns, eval_episodes=NUM_EVAL_EPISODES,
                   seeds_solved=sum(r >= SOLVED for r in returns),
                   mean_return=round(statistics.fmean(returns), 2))
    emit(row)
    return wall


def run_solve(num_seeds: int) -> dict:
    medians = {}
    for algo in ("pqn", "dqn"):
        cache = tempfile.mkdtemp(prefix=f"qlearn-cache-{algo}-")
        env = {**os.environ, "QLEARN_CACHE_DIR": cache}
        times = []
        for index, seed in enumerate([0] + list(range(num_seeds))):
            warmup = index == 0  # the first run only fills the cache
            launch = time.time()
            proc = subprocess.run([sys.executable, __file__, "--child", "solve", "--algo",
                                   algo, "--seed", str(seed), "--launch", repr(launch)],
                                  capture_output=True, text=True, env=env)
            wall = time.time() - launch
            if proc.returncode != 0:
                emit({"benchmark": "time_to_solve", "algo": algo, "seed": seed,
                      "error": proc.stderr.strip()[-800:]})
                continue
            row = _last_json(proc.stdout)
            row.update(benchmark="time_to_solve", process_wall_s=round(wall, 2),
                       phase="warmup (cold cache, not counted)" if warmup else "warm cache")
            if algo == "pqn":
                row["setting"] = {k: list(v) if isinstance(v, tuple) else v
                                  for k, v in PQN_SOLVE.items()}
            emit(row)
            if warmup:
                continue
            times.append(row["time_to_solve_s"] if row["solved"] else float("inf"))
        medians[algo] = statistics.median(times) if times else None
        emit({"benchmark": "time_to_solve", "algo": algo, "seeds": num_seeds,
              "solved": sum(t != float("inf") for t in times),
              "median_time_to_solve_s": medians[algo], "eval_period": SOLVE_EVAL_PERIOD,
              "eval_episodes": 10})
    return medians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("ab", "c", "all"), default="all")
    parser.add_argument("--peer-dir", default="/tmp/peers/purejaxql",
                        help="scratch folder holding purejaxql's exported tree")
    parser.add_argument("--peer-python", default="/tmp/peer-venv/bin/python",
                        help="python of the venv that runs purejaxql")
    parser.add_argument("--rounds", type=int, default=2, help="alternating (a)/(b) rounds")
    parser.add_argument("--solve-seeds", type=int, default=3)
    parser.add_argument("--save-root", default=None,
                        help="where purejaxql saves its params (default: a temp folder)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--algo", default="pqn", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--launch", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--models", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child == "qlearn-pqn":
        return child_qlearn_pqn()
    if args.child == "solve":
        return child_solve(args.algo, args.seed, args.launch)
    if args.child == "peer-eval":
        return child_peer_eval(args.peer_dir, args.models, NUM_EVAL_EPISODES)

    peer_dir = str(Path(args.peer_dir).resolve())
    save_root = args.save_root or tempfile.mkdtemp(prefix="purejaxql-models-")
    walls = {"qlearn": [], "purejaxql": []}
    if args.part in ("ab", "all"):
        for round_index in range(1, args.rounds + 1):
            # alternate which goes first, so neither always runs on a cooler machine
            order = ("qlearn", "purejaxql") if round_index % 2 else ("purejaxql", "qlearn")
            for library in order:
                wall = (run_qlearn(round_index) if library == "qlearn" else
                        run_purejaxql(round_index, peer_dir, args.peer_python, save_root))
                if wall is not None:
                    walls[library].append(wall)
    medians = run_solve(args.solve_seeds) if args.part in ("c", "all") else {}
    summary = {"benchmark": "summary"}
    if walls["qlearn"] and walls["purejaxql"]:
        summary.update(
            qlearn_wall_s=[round(w, 2) for w in walls["qlearn"]],
            purejaxql_wall_s=[round(w, 2) for w in walls["purejaxql"]],
            ratio_qlearn_over_purejaxql_wall_per_round=[
                round(q / p, 3) for q, p in zip(walls["qlearn"], walls["purejaxql"])],
            ratio_qlearn_over_purejaxql_wall_median=round(
                statistics.median(walls["qlearn"]) / statistics.median(walls["purejaxql"]), 3))
    if medians.get("pqn") and medians.get("dqn"):
        summary["ratio_pqn_over_dqn_time_to_solve"] = round(medians["pqn"] / medians["dqn"], 3)
    emit(summary)


if __name__ == "__main__":
    main()
