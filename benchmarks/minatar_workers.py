"""What ``minatar_suite.py --workers N`` buys: env steps per second of a suite job's
preset on Breakout-MinAtar, one job alone on every usable CPU against N jobs at once,
each pinned to its share as the suite pins them (``minatar_suite.worker_cpus`` and
``job_env``).

    python benchmarks/minatar_workers.py                      # 2 workers, three presets
    python benchmarks/minatar_workers.py --presets minatar --steps 20000 --workers 2

Each run is a fresh process: the preset with its seeds vmapped, ``--steps`` env steps,
learning from step 1,000, one greedy episode at the end; its pace is the env steps per
second per seed over the second half of the run (compiling left out). Prints one JSON line
per preset: every run's pace, the N pinned runs' sum and its ratio to the run alone.
Nothing else should run meanwhile: the figure is the machine's, not the job's.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import minatar_suite  # noqa: E402

GAME = "Breakout-MinAtar"


def pace(preset: str, steps: int, seeds: int, out: Path) -> float:
    """Train ``preset`` into ``out``; env steps per second per seed, second half."""
    import qlearn

    qlearn.train(env=GAME, preset=preset, seeds=seeds, total_steps=steps, eval_period=steps,
                 num_eval_episodes=1, learning_starts=1000, out=out, tensorboard=False)
    with open(out / "training.csv") as rows:
        late = [r for r in csv.DictReader(rows)
                if r["seed"] == "0" and int(r["step"]) >= steps // 2]
    if len(late) < 2 or late[-1]["wall_s"] == late[0]["wall_s"]:
        raise SystemExit(f"minatar_workers: --steps {steps} is too short to time "
                         f"(fewer than two progress rows in its second half)")
    return (int(late[-1]["step"]) - int(late[0]["step"])) / (
        float(late[-1]["wall_s"]) - float(late[0]["wall_s"]))


def start(preset: str, steps: int, seeds: int, out: Path, cpus: list[int] | None):
    return subprocess.Popen([sys.executable, __file__, "--child", preset, "--steps",
                             str(steps), "--seeds", str(seeds), "--out", str(out),
                             *minatar_suite.cpus_flag(cpus)],
                            env=minatar_suite.job_env(cpus), stdout=subprocess.PIPE,
                            text=True)


def result(proc) -> float:
    out, _ = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"minatar_workers: a run ended with status {proc.returncode}")
    return json.loads(out.strip().splitlines()[-1])["pace"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="minatar,rainbow-minatar,qr-dqn-minatar")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=12_000)
    parser.add_argument("--seeds", type=int, default=minatar_suite.SEEDS)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--cpus", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        minatar_suite.pin(args.cpus)
        print(json.dumps({"pace": pace(args.child, args.steps, args.seeds, args.out)}))
        return 0
    try:
        shares = minatar_suite.worker_cpus(args.workers)
    except ValueError as error:
        parser.error(str(error))
    with tempfile.TemporaryDirectory() as scratch:
        for preset in [p for p in args.presets.split(",") if p]:
            alone = result(start(preset, args.steps, args.seeds,
                                 Path(scratch) / f"{preset}-alone", None))
            runs = [start(preset, args.steps, args.seeds, Path(scratch) / f"{preset}-{i}",
                          cpus) for i, cpus in enumerate(shares)]
            pinned = [result(proc) for proc in runs]
            print(json.dumps({
                "preset": preset, "game": GAME, "seeds": args.seeds, "steps": args.steps,
                "alone_steps_per_s_per_seed": round(alone, 1),
                "pinned_steps_per_s_per_seed": [round(p, 1) for p in pinned],
                "cpus": [len(cpus) for cpus in shares],
                "ratio_combined_to_alone": round(sum(pinned) / alone, 2)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
