"""DQN on CartPole-v1 with CleanRL's settings: qlearn beside PureJaxRL's dqn.py.

Prints one JSON object per line. Every run is a fresh process, the two libraries
alternating back to back, no compilation cache (QLEARN_CACHE_DIR="" for qlearn; JAX's
own cache is off unless configured). Wall time: inside each process, from just after
the imports to the end of training (compiling included, the final evaluation of qlearn
included; PureJaxRL has none, so its 10 greedy episodes run after its clock stops).

(a) ``qlearn``: ``qlearn.train(DQNConfig(**CLEANRL), num_envs=10, eval_period=500_000)``,
    500k env steps, ``seeds`` vmapped in one program, 10 greedy episodes per seed at the
    end (``benchmarks/cartpole.py``'s CLEANRL settings).
(b) ``purejaxrl``: their purejaxrl/dqn.py, unmodified, from the scratch folder
    ``--peer-dir`` with ``--peer-python``, through ``benchmarks/peer_shims/purejaxrl_dqn.py``
    (gymnax 1.x step shim; NUM_SEEDS set in their config dict; their final parameters
    kept and scored with 10 greedy episodes per seed). Their defaults are CleanRL's
    CartPole settings except: 10 envs (CleanRL 1), and their ``done`` is
    terminated | truncated (a time-limit end does not bootstrap).

    python benchmarks/peers.py --peer-dir /tmp/peers/purejaxrl \
        --peer-python /tmp/peer-venv/bin/python --seeds 1 8 --rounds 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
NUM_ENVS = 10


def qlearn_child(num_seeds: int, seed: int) -> None:
    """One timed qlearn run (in its own process); prints a JSON line."""
    sys.path.insert(0, str(HERE))
    from cartpole import CLEANRL, CLEANRL_STEPS

    import qlearn

    start = time.perf_counter()
    result = qlearn.train(qlearn.DQNConfig(**CLEANRL), env="CartPole-v1", seeds=num_seeds,
                          seed=seed, total_steps=CLEANRL_STEPS, num_envs=NUM_ENVS,
                          eval_period=CLEANRL_STEPS, num_eval_episodes=10)
    wall = time.perf_counter() - start
    last = max(row["step"] for row in result.metrics)
    finals = [row["eval_return_mean"] for row in result.metrics if row["step"] == last]
    print(json.dumps({"library": "qlearn", "num_seeds": num_seeds, "wall_s": round(wall, 2),
                      "final_eval_return": finals,
                      "final_eval_return_mean": sum(finals) / len(finals)}), flush=True)


def run(command: list[str], env: dict) -> dict:
    out = subprocess.run(command, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"{command} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def loadavg() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peer-dir", default=None,
                        help="PureJaxRL checkout (their purejaxrl/dqn.py); none: qlearn only")
    parser.add_argument("--peer-python", default=sys.executable,
                        help="python of a venv with gymnax, flashbax, wandb")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        qlearn_child(args.child, args.seed)
        return
    q_env = {**os.environ, "QLEARN_CACHE_DIR": ""}
    peer_env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    shim = HERE / "peer_shims" / "purejaxrl_dqn.py"
    for num_seeds in args.seeds:
        walls = {"qlearn": [], "purejaxrl": []}
        for round_ in range(args.rounds):
            rows = {}
            load = loadavg()
            rows["qlearn"] = run([sys.executable, __file__, "--child", str(num_seeds),
                                  "--seed", str(args.seed)], q_env)
            print(json.dumps({**rows["qlearn"], "round": round_, "loadavg_before": load}),
                  flush=True)
            if args.peer_dir:
                script = str(Path(args.peer_dir) / "purejaxrl" / "dqn.py")
                rows["purejaxrl"] = run([args.peer_python, str(shim), script,
                                         "--num-seeds", str(num_seeds)], peer_env)
                print(json.dumps({**rows["purejaxrl"], "round": round_}), flush=True)
            for name, row in rows.items():
                walls[name].append(row["wall_s"])
            if "purejaxrl" in rows:
                print(json.dumps({
                    "num_seeds": num_seeds, "round": round_,
                    "qlearn_wall_s": rows["qlearn"]["wall_s"],
                    "purejaxrl_wall_s": rows["purejaxrl"]["wall_s"],
                    "ratio_qlearn_over_purejaxrl": round(
                        rows["qlearn"]["wall_s"] / rows["purejaxrl"]["wall_s"], 3),
                    "qlearn_final": rows["qlearn"]["final_eval_return_mean"],
                    "purejaxrl_final": rows["purejaxrl"]["final_eval_return_mean"],
                    "loadavg_before": load, "loadavg_after": loadavg()}), flush=True)
        if args.peer_dir and args.rounds > 1:
            q, p = statistics.median(walls["qlearn"]), statistics.median(walls["purejaxrl"])
            print(json.dumps({"num_seeds": num_seeds, "summary": "median",
                              "qlearn_wall_s": q, "purejaxrl_wall_s": p,
                              "ratio_qlearn_over_purejaxrl": round(q / p, 3)}), flush=True)


if __name__ == "__main__":
    main()
