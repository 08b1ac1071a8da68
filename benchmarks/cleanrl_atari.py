"""DQN on Breakout beside CleanRL's dqn_atari_jax.py, same settings; one JSON object per line.

Both: Nature CNN, batch 32, an update every 4 env steps, one env, Adam lr 1e-4, squared
TD loss, target copy every 1,000 steps, no Double DQN, epsilon 1 -> 0.01 over 10% of the
run, ``--learning-starts`` random steps then learning to ``--total-steps``, replay of
``--buffer-size``. Each run is a fresh process, the two alternating back to back
(``--rounds``). Measured inside each run: the training steps per second over the
learning phase (from the step learning starts to the last, compiling of the update
included on both sides) and over its second half (steady), and the process's wall time.

* ``qlearn``: ``qlearn.api.make_configs(env="ALE/Breakout-v5", preset="atari-nature",
  ...)`` on the host loop with the settings above, qlearn's native ALE vector env
  (``atari_backend="native"``; ``--backend gymnasium`` for its Gymnasium wrappers), no
  evaluation until the end (one random episode, outside the timed phase).
* ``cleanrl``: their cleanrl/dqn_atari_jax.py from ``--peer-dir`` (fetched, not
  committed) with ``--peer-python``, through ``peer_shims/cleanrl_gymnasium1.py``
  (Gymnasium 1.x names); its rates come from the cumulative ``SPS:`` lines it prints
  every 100 steps of learning: a step k at rate s_k was reached k / s_k seconds after its
  start, so the phase from k0 to k1 took k1 / s_k1 - k0 / s_k0 seconds.

    python benchmarks/cleanrl_atari.py --peer-dir /tmp/peers/cleanrl \\
        --peer-python /tmp/cleanrl-venv/bin/python --rounds 2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

SHIM = Path(__file__).resolve().parent / "peer_shims" / "cleanrl_gymnasium1.py"


def emit(row: dict) -> None:
    print(json.dumps(row), flush=True)


def child_qlearn(total: int, starts: int, buffer: int, backend: str) -> None:
    start = time.perf_counter()
    import qlearn
    from qlearn.agents import dqn
    from qlearn.loops import host

    half = (total - starts) // 2
    agent, train = qlearn.api.make_configs(
        env="ALE/Breakout-v5", preset="atari-nature", num_envs=1, total_steps=total,
        learning_starts=starts, buffer_size=buffer, batch_size=32, train_period=4,
        learning_rate=1e-4, adam_eps=1e-8, loss="squared", target_update_period=1_000,
        double_q=False, epsilon_end=0.01, epsilon_decay_steps=total // 10,
        eval_period=10**9, checkpoint_period=math.gcd(starts, half),
        num_eval_episodes=1, eval_epsilon=1.0, num_heldout_states=16,
        atari_backend=backend)
    trainer = host.make_trainer(agent, train)
    times = {}
    trainer.run(lambda state, metrics: times.setdefault(int(metrics["step"][0]),
                                                        time.perf_counter()),
                dqn.hyperparams(agent))
    trainer.close()
    steps = sorted(times)
    learn_start = max(s for s in steps if s <= starts)
    mid = max(s for s in steps if s <= starts + half)
    print(json.dumps({
        "chunk_ends": steps, "process_wall_s": round(time.perf_counter() - start, 1),
        "learning_steps_per_s": round((steps[-1] - learn_start)
                                      / (times[steps[-1]] - times[learn_start]), 1),
        "steady_steps_per_s": round((steps[-1] - mid) / (times[steps[-1]] - times[mid]), 1)}))


def _rates(stdout: str, starts: int, total: int) -> dict:
    """Learning-phase rates from CleanRL's cumulative SPS lines (see the docstring)."""
    sps = [int(x) for x in re.findall(r"^SPS: (\d+)", stdout, re.M)]
    # their SPS prints come at global_step = starts + 100 j (j = 1, 2, ...)
    points = [(starts + 100 * (j + 1), s) for j, s in enumerate(sps) if s > 0]
    (k0, s0), (k1, s1) = points[0], points[-1]
    km, sm = min(points, key=lambda p: abs(p[0] - (k0 + k1) / 2))
    return {"sps_lines": len(sps),
            "learning_steps_per_s": round((k1 - k0) / (k1 / s1 - k0 / s0), 1),
            "steady_steps_per_s": round((k1 - km) / (k1 / s1 - km / sm), 1)}


def run_cleanrl(args) -> dict:
    command = [args.peer_python, str(SHIM), "cleanrl/dqn_atari_jax.py",
               "--env-id", "BreakoutNoFrameskip-v4", "--total-timesteps", str(args.total_steps),
               "--learning-starts", str(args.learning_starts),
               "--buffer-size", str(args.buffer_size), "--seed", "1"]
    start = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, cwd=args.peer_dir,
                          env={**os.environ, "PYTHONPATH": args.peer_dir})
    row = {"library": "cleanrl", "command": " ".join(command[2:]),
           "process_wall_s": round(time.perf_counter() - start, 1), "load": os.getloadavg()[0]}
    if proc.returncode != 0:
        return {**row, "error": proc.stderr.strip()[-1500:]}
    return {**row, **_rates(proc.stdout, args.learning_starts, args.total_steps)}


def run_qlearn(args) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child", "--total-steps",
                           str(args.total_steps), "--learning-starts", str(args.learning_starts),
                           "--buffer-size", str(args.buffer_size), "--backend", args.backend],
                          capture_output=True, text=True)
    row = {"library": "qlearn", "backend": args.backend, "load": os.getloadavg()[0]}
    if proc.returncode != 0:
        return {**row, "error": proc.stderr.strip()[-1500:]}
    return {**row, **json.loads(proc.stdout.strip().splitlines()[-1])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peer-dir", default="/tmp/peers/cleanrl")
    parser.add_argument("--peer-python", default="/tmp/cleanrl-venv/bin/python")
    parser.add_argument("--total-steps", type=int, default=6_000)
    parser.add_argument("--learning-starts", type=int, default=2_000)
    parser.add_argument("--buffer-size", type=int, default=10_000)
    parser.add_argument("--backend", default="native", choices=("native", "gymnasium"))
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child_qlearn(args.total_steps, args.learning_starts, args.buffer_size,
                            args.backend)
    rates = {"qlearn": [], "cleanrl": []}
    for round_index in range(1, args.rounds + 1):
        order = ("qlearn", "cleanrl") if round_index % 2 else ("cleanrl", "qlearn")
        for library in order:
            row = run_qlearn(args) if library == "qlearn" else run_cleanrl(args)
            emit({"benchmark": "atari_dqn_vs_cleanrl", "round": round_index, **row})
            if "learning_steps_per_s" in row:
                rates[library].append(row["learning_steps_per_s"])
    if rates["qlearn"] and rates["cleanrl"]:
        q, c = rates["qlearn"], rates["cleanrl"]
        emit({"benchmark": "summary", "qlearn_learning_steps_per_s": q,
              "cleanrl_learning_steps_per_s": c,
              "ratio_qlearn_over_cleanrl_median": round(statistics.median(q)
                                                        / statistics.median(c), 3)})


if __name__ == "__main__":
    main()
