"""PQN on MinAtar beside purejaxql's pqn_minatar.py, same config; one JSON object per line.

Per game (``--games``), back to back, each a fresh process timed by this parent from
process start to exit (imports, compiling, training and the evaluations during training
included), one seed each:

* ``qlearn``: qlearn PQN with purejaxql's ``config/alg/pqn_minatar.yaml`` values (128
  envs x 32 steps, 2 epochs x 32 minibatches, LayerNorm MinAtar CNN, RAdam lr 5e-4
  decaying linearly to 0, max grad norm 10, gamma 0.99, lambda 0.65, epsilon 1 -> 0.05
  over 10% of the run, rewards unscaled), 32 greedy evaluation episodes every 5% of the
  run; the last one is the final return.
* ``purejaxql``: their pqn_minatar.py ``+alg=pqn_minatar alg.ENV_NAME=GAME``, run
  unmodified from ``--peer-dir`` through ``peer_shims/gymnax_5tuple.py`` (gymnax 1.x's
  step API), with ``alg.TOTAL_TIMESTEPS`` and ``alg.TOTAL_TIMESTEPS_DECAY`` set to
  ``--steps`` (their config's knob for shorter runs; both decay over the run, as qlearn's
  do). Their own test during training (128 envs, every 5%) runs as published. Their saved
  parameters are then evaluated greedily, 32 episodes, with their QNetwork class, in a
  separate process (not timed).

Both run purejaxql's update count: steps // (128 x 32) updates (5M -> 1,220 updates,
4,997,120 env steps).

    python benchmarks/pqn_minatar.py --peer-dir /tmp/peers/purejaxql \\
        --peer-python /tmp/peer-venv/bin/python --steps 5000000

For the MinAtar suite (``minatar_suite.py``) the peer alone, at the suite's budget and
seeds: ``--suite`` runs purejaxql with ``NUM_SEEDS=3`` (vmapped, as their script does) at
1M env steps on each game without a result file and writes
``benchmarks/results/minatar/<game>__purejaxql.jsonl`` in the suite's format; each
seed's final return is the greedy return (32 episodes) of its saved parameters, its
curve their script's own test during training, which it reports only to W&B: the run
turns their W&B reporting on in offline mode with their ``WANDB_LOG_ALL_SEEDS`` option
and reads the log back (``wandb_file.py``). The suite's
qlearn PQN job is the other side of the comparison.

    python benchmarks/pqn_minatar.py --suite --games Breakout-MinAtar
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pqn import SHIM, _last_json, emit, greedy_returns  # noqa: E402

NUM_ENVS, ROLLOUT = 128, 32
EPISODES = 32
PEER_TEST_ENVS = 128  # pqn_minatar.yaml's TEST_NUM_ENVS
# the MinAtar suite's games, budget and seeds (benchmarks/minatar_suite.py)
SUITE_GAMES = ("Asterix-MinAtar", "Breakout-MinAtar", "Freeway-MinAtar", "Seaquest-MinAtar",
               "SpaceInvaders-MinAtar")
SUITE_STEPS, SUITE_SEEDS = 1_000_000, 3
# purejaxql's pqn_minatar.yaml in qlearn's PQNConfig fields (epsilon decay: 10% of the run)
CONFIG = dict(network="minatar_cnn", norm="layer_norm", optimizer="radam",
              learning_rate=5e-4, learning_rate_decay=True, max_grad_norm=10.0, gamma=0.99,
              td_lambda=0.65, rollout_steps=ROLLOUT, num_epochs=2, num_minibatches=32,
              epsilon_start=1.0, epsilon_end=0.05, reward_scale=1.0)


def child_qlearn(game: str, steps: int) -> None:
    import qlearn
    from qlearn.agents.pqn import PQNConfig

    period = max(1, steps // 20 // (NUM_ENVS * ROLLOUT)) * NUM_ENVS * ROLLOUT
    config = PQNConfig(**CONFIG, epsilon_decay_steps=steps // 10)
    result = qlearn.train(config, env=game, num_envs=NUM_ENVS, total_steps=steps, seed=0,
                          eval_period=period, num_eval_episodes=EPISODES, out=None)
    rows = [r for r in result.metrics if r["eval_return_mean"] == r["eval_return_mean"]]
    print(json.dumps({"env_steps": rows[-1]["step"], "final_return": rows[-1]["eval_return_mean"],
                      "evals": [[r["step"], round(r["eval_return_mean"], 2)] for r in rows]}))


def child_peer_eval(peer_dir: str, models: str, game: str, wandb_dir: str | None) -> None:
    """Under the peer venv: greedy returns of purejaxql's saved parameters, and each seed's
    test-during-training curve from their W&B offline run if ``wandb_dir`` is given."""
    sys.path.insert(0, peer_dir)
    import gymnax
    import jax
    import jax.numpy as jnp
    from omegaconf import OmegaConf
    from purejaxql.pqn_minatar import QNetwork  # their network class, their file
    from purejaxql.utils.save_load import load_params

    paths = sorted(Path(models).glob("*.safetensors"),
                   key=lambda p: int(re.search(r"vmap(\d+)", p.name).group(1)))
    config = OmegaConf.load(next(Path(models).glob("*_config.yaml")))
    env, env_params = gymnax.make(game)  # gymnax 1.x: step returns 6 values
    network = QNetwork(action_dim=env.action_space(env_params).n,
                       norm_type=config["NORM_TYPE"], norm_input=config.get("NORM_INPUT", False))
    init = network.init(jax.random.PRNGKey(0),
                        jnp.zeros((1, *env.observation_space(env_params).shape)), train=False)
    evaluate = jax.jit(lambda variables, key: greedy_returns(network, variables, env,
                                                             env_params, key, EPISODES))
    finals = [float(evaluate({"params": load_params(path), "batch_stats": init["batch_stats"]},
                             jax.random.PRNGKey(10_000 + i)).mean())
              for i, path in enumerate(paths)]
    out = {"final_return": finals[0], "finals": finals}
    if wandb_dir is not None:
        seed_keys = jax.random.split(jax.random.PRNGKey(config["SEED"]), len(paths))[:, 0]
        out["test_curves"] = peer_test_curves(wandb_dir, [int(k) for k in seed_keys], config)
    print(json.dumps(out))


def peer_test_curves(wandb_dir: str, seed_keys: list[int], config) -> list[list]:
    """Each seed's [[env step, their test return], ...] from purejaxql's W&B offline run
    (``WANDB_LOG_ALL_SEEDS`` prefixes every metric with ``rng<first word of the seed's
    key>/``). Their test runs ``TEST_NUM_ENVS`` greedy envs for one episode's step limit
    every ``TEST_INTERVAL`` of the updates and logs the mean return of the episodes that
    ended; between tests every row repeats the last one, so only the rows of the updates
    that ran a test are kept."""
    from wandb_file import history

    updates = config["TOTAL_TIMESTEPS"] // config["NUM_STEPS"] // config["NUM_ENVS"]
    interval = int(updates * config["TEST_INTERVAL"])
    _, rows = history(Path(wandb_dir))
    curves = []
    for key in seed_keys:
        name, step = f"rng{key}/test/returned_episode_returns", f"rng{key}/env_step"
        curves.append([[int(row[step]), float(row[name])] for row in rows
                       if name in row and int(row[f"rng{key}/update_steps"]) % interval == 0])
    return curves


def run_qlearn(game: str, steps: int) -> None:
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, __file__, "--child", "qlearn", "--game", game,
                           "--steps", str(steps)], capture_output=True, text=True,
                          env={**os.environ, "QLEARN_CACHE_DIR": ""})
    row = {"benchmark": "pqn_minatar", "library": "qlearn", "game": game,
           "wall_s": round(time.perf_counter() - start, 1), "load": os.getloadavg()[0]}
    if proc.returncode != 0:
        row["error"] = proc.stderr.strip()[-800:]
    else:
        row.update(_last_json(proc.stdout), eval_episodes=EPISODES)
    emit(row)


def run_purejaxql(game: str, steps: int, peer_dir: str, peer_python: str, save: Path,
                  seeds: int = 1, test_curves: bool = False) -> dict:
    """Their script, then the greedy evaluation of its saved parameters. ``test_curves``:
    their W&B reporting on, offline into ``save`` (their own option: every seed's metrics,
    their test returns among them), read back by the evaluation."""
    wandb = "offline" if test_curves else "disabled"
    env = {**os.environ, "PYTHONPATH": peer_dir, "WANDB_MODE": wandb, "WANDB_DIR": str(save),
           "WANDB_SILENT": "true"}
    command = [peer_python, str(SHIM), "purejaxql/pqn_minatar.py", "+alg=pqn_minatar",
               f"alg.ENV_NAME={game}", f"alg.TOTAL_TIMESTEPS={steps}",
               f"alg.TOTAL_TIMESTEPS_DECAY={steps}", f"NUM_SEEDS={seeds}",
               f"SAVE_PATH={save}", f"WANDB_MODE={wandb}"]
    if test_curves:
        command.append("++alg.WANDB_LOG_ALL_SEEDS=True")
    start = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, env=env, cwd=peer_dir)
    row = {"benchmark": "pqn_minatar", "library": "purejaxql", "game": game,
           "command": " ".join(command[2:]), "wall_s": round(time.perf_counter() - start, 1),
           "load": os.getloadavg()[0]}
    took = re.search(r"Took ([0-9.]+) seconds", proc.stdout)
    if proc.returncode != 0 or took is None:
        row["error"] = (proc.stderr or proc.stdout).strip()[-800:]
        emit(row)
        return row
    row["took_s"] = round(float(took.group(1)), 1)
    evaluate = [peer_python, __file__, "--child", "peer-eval", "--game", game,
                "--peer-dir", peer_dir, "--models", str(save / game)]
    if test_curves:
        evaluate += ["--wandb-dir", str(save / "wandb")]
    evaluation = subprocess.run(evaluate, capture_output=True, text=True, env=env)
    if evaluation.returncode != 0:
        row["eval_error"] = evaluation.stderr.strip()[-800:]
    else:
        row.update(_last_json(evaluation.stdout), eval_episodes=EPISODES)
    emit(row)
    return row


PEER_MACHINE = ("import json, os, platform, jax; d = jax.devices()[0]; print(json.dumps("
                "{'platform': platform.platform(), 'python': platform.python_version(), "
                "'cpu_count': os.cpu_count(), 'jax': jax.__version__, "
                "'device': f'{d.platform}:{d.device_kind}'}))")


def peer_machine(peer_python: str) -> dict:
    """The machine and the peer venv's Python and JAX, as the suite's headers record them."""
    done = subprocess.run([peer_python, "-c", PEER_MACHINE], capture_output=True, text=True)
    try:
        return json.loads(done.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        return {"cpu_count": os.cpu_count()}


def suite_result(game: str, steps: int, seeds: int, peer_dir: str, peer_python: str,
                 results_dir: Path) -> None:
    """One game of the peer at the MinAtar suite's budget, as a suite result file."""
    path = results_dir / f"{game}__purejaxql.jsonl"
    if path.exists():
        return emit({"job": path.stem, "status": "done"})
    with tempfile.TemporaryDirectory(prefix="purejaxql-suite-") as save:
        row = run_purejaxql(game, steps, peer_dir, peer_python, Path(save), seeds,
                            test_curves=True)
    if "finals" not in row:
        return None
    final_step = steps // (NUM_ENVS * ROLLOUT) * NUM_ENVS * ROLLOUT
    peer_commit = subprocess.run(["git", "-C", peer_dir, "rev-parse", "HEAD"],
                                 capture_output=True, text=True).stdout.strip()
    header = {"kind": "header", "job": path.stem, "game": game, "algo": "purejaxql",
              "commit": peer_commit, "command": "python benchmarks/pqn_minatar.py --suite "
              f"--games {game} --peer-dir {peer_dir} --peer-python {peer_python}",
              "peer_command": row["command"],
              "machine": {**peer_machine(peer_python), "load_avg_end": row["load"]},
              "wall_s": row["wall_s"], "took_s": row["took_s"], "final_step": final_step,
              "settings": {"algo": "purejaxql", "preset": "pqn_minatar.yaml", "env": game,
                           "total_steps": steps, "num_seeds": seeds, "num_envs": NUM_ENVS,
                           "num_eval_episodes": EPISODES, "eval_epsilon": 0.0,
                           "repeat_action_probability": 0.0}}
    curves = row.get("test_curves") or [[] for _ in row["finals"]]
    if any(curves):
        header["curve"] = (f"their test during training: mean return of the episodes that "
                           f"{PEER_TEST_ENVS} greedy envs end within the game's step limit, "
                           f"every 5% of the updates; final return: the greedy evaluation "
                           f"({EPISODES} episodes) of the saved parameters")
    lines = [header] + [{"kind": "seed", "seed": i, "curve": curve or [[final_step, value]],
                         "final_return": value}
                        for i, (value, curve) in enumerate(zip(row["finals"], curves))]
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    emit({"job": path.stem, "status": "written", "finals": row["finals"]})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="+",
                        default=["Breakout-MinAtar", "SpaceInvaders-MinAtar"])
    parser.add_argument("--steps", type=int, default=5_000_000)
    parser.add_argument("--peer-dir", default="/tmp/peers/purejaxql")
    parser.add_argument("--peer-python", default="/tmp/peer-venv/bin/python")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--game", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--models", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--wandb-dir", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--suite", action="store_true",
                        help="the peer alone at the MinAtar suite's budget (1M env steps, "
                             "3 seeds, all five games unless --games), as suite result files")
    parser.add_argument("--results-dir", type=Path,
                        default=Path(__file__).resolve().parent / "results" / "minatar")
    args = parser.parse_args()
    steps = args.steps // (NUM_ENVS * ROLLOUT) * NUM_ENVS * ROLLOUT
    if args.child == "qlearn":
        return child_qlearn(args.game, steps)
    if args.child == "peer-eval":
        return child_peer_eval(args.peer_dir, args.models, args.game, args.wandb_dir)
    peer_dir = str(Path(args.peer_dir).resolve())
    if args.suite:
        games = args.games if "--games" in sys.argv else SUITE_GAMES
        for game in games:
            suite_result(game, SUITE_STEPS, SUITE_SEEDS, peer_dir, args.peer_python,
                         args.results_dir)
        return None
    save = Path(tempfile.mkdtemp(prefix="purejaxql-minatar-"))
    for game in args.games:
        run_qlearn(game, steps)
        run_purejaxql(game, args.steps, peer_dir, args.peer_python, save)


if __name__ == "__main__":
    main()
