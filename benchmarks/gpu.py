"""The GPU checks of ``benchmarks/gpu.sh`` (issue 18 item 6); one JSON line per result.
It runs on a CPU too, slowly: try it there with small sizes (``--steps 4000
--seed-counts 1 2 --pqn-steps 8192 --batch-sizes 8``).

* ``cartpole``: qlearn's default DQN on CartPole-v1 with 1, 64 and 1024 vmapped seeds,
  one program (one compile) each; wall seconds including the compile, env steps per
  second summed over seeds, and the final greedy return (mean over seeds).
* ``update``: one Nature-CNN DQN update at batch 32 and 256 (``benchmarks/atari.py``'s
  ``part_update``: ms per update and the FLOP rate from XLA's cost analysis).
* ``pqn_minatar``: PQN with purejaxql's MinAtar setting (128 envs x 32 steps, 2 epochs x
  32 minibatches, lambda 0.65, lr 5e-4 decaying, LayerNorm, epsilon 1 -> 0.05 over the
  first 10% of the run) on Asterix-MinAtar for ``--pqn-steps`` env steps.

    python benchmarks/gpu.py --parts cartpole update pqn_minatar
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

import qlearn
from qlearn.agents.configs import PQNConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from atari import part_update  # noqa: E402  (the same measurement as on the CPU)

PQN_MINATAR = dict(network="minatar_cnn", norm="layer_norm", rollout_steps=32,
                   num_epochs=2, num_minibatches=32, td_lambda=0.65, learning_rate=5e-4,
                   learning_rate_decay=True, optimizer="radam", max_grad_norm=10.0,
                   gamma=0.99, epsilon_start=1.0, epsilon_end=0.05, reward_scale=1.0,
                   exploration="epsilon_greedy_mixture")


def emit(**fields) -> None:
    print(json.dumps({"device": jax.devices()[0].device_kind, **fields}), flush=True)


def final_return(result) -> float:
    last = [r for r in result.metrics if r["step"] == result.metrics[-1]["step"]]
    return round(sum(r["eval_return_mean"] for r in last) / len(last), 1)


def part_cartpole(steps: int, seed_counts: list[int]) -> None:
    for seeds in seed_counts:
        start = time.perf_counter()
        result = qlearn.train(env="CartPole-v1", seeds=seeds, total_steps=steps,
                              eval_period=steps, num_eval_episodes=10)
        wall = time.perf_counter() - start
        emit(part="cartpole", seeds=seeds, env_steps=steps, wall_s=round(wall, 2),
             env_steps_per_s_all_seeds=round(seeds * steps / wall),
             final_return=final_return(result))


def part_pqn_minatar(steps: int) -> None:
    config = PQNConfig(**PQN_MINATAR, epsilon_decay_steps=max(1, steps // 10))
    start = time.perf_counter()
    result = qlearn.train(config, env="Asterix-MinAtar", num_envs=128, total_steps=steps,
                          eval_period=steps, num_eval_episodes=32)
    wall = time.perf_counter() - start
    emit(part="pqn_minatar", env="Asterix-MinAtar", env_steps=steps, wall_s=round(wall, 2),
         env_steps_per_s=round(steps / wall), final_return=final_return(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", default=["cartpole", "update", "pqn_minatar"],
                        choices=("cartpole", "update", "pqn_minatar"))
    parser.add_argument("--steps", type=int, default=100_000, help="CartPole env steps")
    parser.add_argument("--seed-counts", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--pqn-steps", type=int, default=2_000_000)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 256])
    args = parser.parse_args()
    emit(part="devices", devices=[str(d) for d in jax.devices()], jax=jax.__version__)
    if "cartpole" in args.parts:
        part_cartpole(args.steps, args.seed_counts)
    if "update" in args.parts:
        for batch_size in args.batch_sizes:
            part_update(batch_size=batch_size, repeats=50)
    if "pqn_minatar" in args.parts:
        part_pqn_minatar(args.pqn_steps)


if __name__ == "__main__":
    main()
