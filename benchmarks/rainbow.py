"""Rainbow's parts on MinAtar: the DQN MinAtar preset, the rainbow-minatar preset, and
each part alone added to the DQN preset (issue #17).

    python benchmarks/rainbow.py --total-steps 2000000 --seeds 5          # the long run
    python benchmarks/rainbow.py --total-steps 2000 --seeds 2 --games Breakout-MinAtar \
        --variants dqn,rainbow --learning-starts 500 --buffer-size 1000   # proves it runs

Variants: "dqn" (``--preset minatar``), "rainbow" (``--preset rainbow-minatar``), and the
minatar preset with one part of rainbow-minatar's: "double", "dueling", "per"
(prioritised replay, alpha 0.5, beta 0.5), "n_step" (n = 3), "c51" (51 atoms on
[-100, 100]) and "noisy" (noisy nets, epsilon 0). Every variant trains ``--seeds`` seeds
at once (vmapped, JAX-native loop) per game.

Prints one JSON line per (game, variant): the final greedy return of every seed, their
IQM with a 95% percentile-bootstrap interval (Agarwal et al. 2021), and the wall time
(compilation included; the same machine for every variant of a call). Then one line per
variant aggregating over games: the IQM (and interval) of the seeds' final returns
divided by the mean final return of "dqn" on the same game (1 = DQN's level), and the
wall time relative to "dqn"'s.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import qlearn
from qlearn.diagnostics.statistics import bootstrap_interval, iqm
from qlearn.presets import PRESETS

GAMES = ("Asterix-MinAtar", "Breakout-MinAtar", "Freeway-MinAtar", "Seaquest-MinAtar",
         "SpaceInvaders-MinAtar")
_RAINBOW = PRESETS["rainbow-minatar"]["agent"]
# One part of rainbow-minatar each, on top of the minatar (DQN) preset.
PARTS = {
    "double": dict(double_q=True),
    "dueling": dict(dueling=True),
    "per": {k: _RAINBOW[k] for k in ("prioritized_replay", "priority_exponent",
                                     "importance_exponent_start", "importance_exponent_end")},
    "n_step": dict(n_step=_RAINBOW["n_step"]),
    "c51": {k: _RAINBOW[k] for k in ("distributional", "num_atoms", "v_min", "v_max")},
    "noisy": dict(noisy_nets=True, noisy_sigma0=_RAINBOW["noisy_sigma0"], epsilon_start=0.0,
                  epsilon_end=0.0, epsilon_schedule="constant"),
}
VARIANTS = ("dqn", "rainbow", *PARTS)


def _run(game: str, variant: str, args) -> dict:
    options = {} if variant in ("dqn", "rainbow") else dict(PARTS[variant])
    for name in ("learning_starts", "buffer_size"):
        if getattr(args, name) is not None:
            options[name] = getattr(args, name)
    preset = "rainbow-minatar" if variant == "rainbow" else "minatar"
    eval_period = args.eval_period or max(args.total_steps // 5, 1)
    start = time.time()
    result = qlearn.train(env=game, preset=preset, seeds=args.seeds,
                          total_steps=args.total_steps, eval_period=eval_period,
                          checkpoint_period=max(args.total_steps, 1),
                          num_envs=args.num_envs, num_eval_episodes=args.num_eval_episodes,
                          tensorboard=False, **options)
    wall = time.time() - start
    last = result.metrics[-1]["step"]
    final = [r["eval_return_mean"] for r in result.metrics if r["step"] == last]
    low, high = bootstrap_interval(final)
    return {"benchmark": "rainbow", "game": game, "variant": variant, "total_steps": last,
            "seeds": args.seeds, "final_returns": [round(x, 3) for x in final],
            "iqm": round(iqm(final), 3), "iqm_low": round(low, 3), "iqm_high": round(high, 3),
            "wall_s": round(wall, 1)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--games", default=",".join(GAMES))
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--total-steps", type=int, default=2_000_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--num-envs", type=int, default=1)
    parser.add_argument("--eval-period", type=int, default=None)
    parser.add_argument("--num-eval-episodes", type=int, default=10)
    parser.add_argument("--learning-starts", type=int, default=None,
                        help="override every variant's (short runs)")
    parser.add_argument("--buffer-size", type=int, default=None,
                        help="override every variant's (short runs)")
    args = parser.parse_args()
    variants = args.variants.split(",")
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        parser.error(f"unknown variants {sorted(unknown)}; allowed: {', '.join(VARIANTS)}")
    qlearn.api.enable_compilation_cache()
    rows = []
    for game in args.games.split(","):
        for variant in variants:
            rows.append(_run(game, variant, args))
            print(json.dumps(rows[-1]), flush=True)
    if "dqn" not in variants:
        return
    for variant in variants:
        ratios, walls = [], []
        for game in args.games.split(","):
            mine = next(r for r in rows if r["game"] == game and r["variant"] == variant)
            base = next(r for r in rows if r["game"] == game and r["variant"] == "dqn")
            scale = abs(float(np.mean(base["final_returns"]))) or 1.0
            ratios += [x / scale for x in mine["final_returns"]]
            walls.append(mine["wall_s"] / max(base["wall_s"], 1e-9))
        low, high = bootstrap_interval(ratios)
        print(json.dumps({"benchmark": "rainbow", "variant": variant, "aggregate": "over games",
                          "iqm_vs_dqn": round(iqm(ratios), 3), "iqm_low": round(low, 3),
                          "iqm_high": round(high, 3),
                          "wall_vs_dqn": round(float(np.mean(walls)), 2)}), flush=True)


if __name__ == "__main__":
    main()
