"""A 16-configuration CartPole grid, per-trial backend against the vmap backend.

The grid: 4 learning rates x 4 Polyak taus (every float, so ``--backend vmap`` trains
it as one program) x 2 seeds, 20k env steps per trial, DQN's defaults otherwise. Each
backend runs ``qlearn sweep`` in a fresh process, back to back, into its own folder and
(with ``--cold``, the default) its own empty compilation cache; ``--warm`` then runs each
again into a new folder on the cache it filled. Prints one JSON line per run (wall
seconds from process start to exit, trials per minute) and the ratio per-trial / vmap,
and checks that both gave the same table.

``--scaling`` measures what a wider program costs: for 2 and for trials x 2 seeds, in a
fresh process each, one training run of ``--steps`` and one of twice as many after a
warm-up run; their difference is the compute of ``--steps`` (the fixed costs of a run,
tracing and loading the program, cancel). On a CPU a program of 16x the seeds takes about
16x the compute (no gain from the wider vectors), so the vmapped grid can gain at most the
per-trial fixed costs.

``--optuna`` then searches the same 16 configurations (as categorical choices) with
Optuna's TPE and median pruning, 16 trials, and prints the env steps it trained until a
trial's final return reached the grid's best (the grid trains 16 x steps).

    python benchmarks/sweep.py                 # cold caches, then warm
    python benchmarks/sweep.py --steps 5000    # a quicker look
    python benchmarks/sweep.py --no-warm --optuna
    python benchmarks/sweep.py --scaling --no-grid

Wall-clock on whatever machine runs this; on a shared machine say so with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LEARNING_RATES = [3e-2, 1e-2, 3e-3, 1e-3]
TAUS = [1.0, 0.1, 0.03, 0.01]


def spec(steps: int, seeds: int) -> dict:
    return {"name": "benchmark-grid", "env": "CartPole-v1", "seeds": seeds,
            "base": {"total_steps": steps, "eval_period": max(steps // 10, 1),
                     "checkpoint_period": steps, "target_update_period": 100},
            "space": {"learning_rate": LEARNING_RATES, "tau": TAUS}}


def finals(out: Path, pruned: bool = False) -> dict[str, float]:
    """Trial folder -> IQM final return, from a sweep's table.csv (``pruned``: only the
    trials the pruner stopped)."""
    import csv

    with open(out / "table.csv") as f:
        return {row["folder"].split("/")[-1]: float(row["final_return_iqm"])
                for row in csv.DictReader(f)
                if not pruned or row["configuration"].endswith("(pruned)")}


def optuna_steps_to(best: float, out: Path) -> dict:
    """Env steps the search trained, in trial order, until a final return >= ``best``."""
    from qlearn.experiment.run_folder import read_metrics

    spent, reached = 0, None
    found = finals(out)
    for folder in sorted(found):  # NNN-...: Optuna's trial number first
        spent += int(max(r["step"] for r in read_metrics(out / "runs" / folder)))
        if reached is None and found[folder] >= best:
            reached = spent
    return {"best": max(found.values()), "steps_to_grid_best": reached, "steps_total": spent,
            "pruned": len(finals(out, pruned=True))}


def run(backend: str, spec_path: Path, out: Path, cache: Path) -> dict:
    """One ``qlearn sweep`` in a fresh interpreter; its wall seconds and trials/min."""
    env = {**os.environ, "QLEARN_CACHE_DIR": str(cache)}
    began = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "qlearn", "sweep", str(spec_path), "--out",
                           str(out), "--backend", backend, "--no-progress"], env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - began
    if done.returncode != 0:
        raise SystemExit(f"{backend}: exit {done.returncode}\n{done.stderr[-2000:]}")
    trials = len(LEARNING_RATES) * len(TAUS)
    return {"backend": backend, "wall_s": round(wall, 2),
            "trials_per_min": round(60 * trials / wall, 2),
            "note": done.stderr.strip().splitlines()[0] if done.stderr.strip() else ""}


def scaling_child(seeds: int, steps: int) -> None:
    """Under ``--child-scaling``: fixed and compute seconds of one ``seeds``-wide run."""
    import qlearn

    options = dict(env="CartPole-v1", seeds=seeds, eval_period=max(steps // 10, 1),
                   target_update_period=100, tau=0.1, out=None)
    seconds = {}
    for label, total in (("warm-up", steps), ("once", steps), ("twice", 2 * steps)):
        began = time.perf_counter()
        qlearn.train(total_steps=total, checkpoint_period=total, **options)
        seconds[label] = time.perf_counter() - began
    compute = seconds["twice"] - seconds["once"]
    print(json.dumps({"seeds": seeds, "steps": steps, "compute_s": round(compute, 2),
                      "fixed_s": round(seconds["once"] - compute, 2)}))


def scaling(steps: int, seeds: int) -> None:
    """Compute of a 2-seed run against a whole grid's width, each in a fresh process."""
    rows = {}
    for width in (seeds, seeds * len(LEARNING_RATES) * len(TAUS)):
        done = subprocess.run([sys.executable, __file__, "--child-scaling", str(width),
                               "--steps", str(steps)], capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"scaling {width}: exit {done.returncode}\n{done.stderr[-2000:]}")
        rows[width] = json.loads(done.stdout.strip().splitlines()[-1])
        print(json.dumps(rows[width]), flush=True)
    narrow, wide = rows[seeds]["compute_s"], rows[max(rows)]["compute_s"]
    print(json.dumps({"compute_wide_over_narrow": round(wide / narrow, 2),
                      "width_ratio": max(rows) // seeds}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--no-warm", dest="warm", action="store_false",
                        help="skip the second, warm-cache run of each backend")
    parser.add_argument("--optuna", action="store_true",
                        help="also the Optuna search (TPE, median pruning) of the same grid")
    parser.add_argument("--scaling", action="store_true",
                        help="also the compute of a 2-seed run against the grid's width")
    parser.add_argument("--no-grid", dest="grid", action="store_false",
                        help="skip the per-trial against vmap comparison")
    parser.add_argument("--child-scaling", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.optuna and not args.grid:
        parser.error("--optuna compares with the grid: leave out --no-grid")
    if args.child_scaling is not None:
        return scaling_child(args.child_scaling, args.steps)
    if args.scaling:
        scaling(args.steps, args.seeds)
    if not args.grid:
        return None
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        spec_path = folder / "grid.json"
        spec_path.write_text(json.dumps(spec(args.steps, args.seeds)))
        results = {}
        for phase in ("cold", "warm") if args.warm else ("cold",):
            for backend in ("local", "vmap"):
                record = run(backend, spec_path, folder / f"{backend}-{phase}",
                             folder / f"cache-{backend}")
                record["cache"] = phase
                results[(backend, phase)] = record
                print(json.dumps(record), flush=True)
            local, vmap = results[("local", phase)], results[("vmap", phase)]
            same = (folder / f"local-{phase}" / "table.csv").read_text() == \
                (folder / f"vmap-{phase}" / "table.csv").read_text()
            print(json.dumps({"cache": phase, "ratio_local_over_vmap":
                              round(local["wall_s"] / vmap["wall_s"], 2),
                              "same_table": same}), flush=True)
        if args.optuna:
            searched = {**spec(args.steps, args.seeds), "search": "optuna", "num_trials": 16,
                        "pruner": "median"}
            optuna_path = folder / "optuna.json"
            optuna_path.write_text(json.dumps(searched))
            record = run("local", optuna_path, folder / "optuna", folder / "cache-local")
            grid = finals(folder / "local-cold")
            record.update(search="optuna", grid_best=max(grid.values()),
                          grid_steps=len(grid) * args.steps,
                          **optuna_steps_to(max(grid.values()), folder / "optuna"))
            print(json.dumps(record), flush=True)


if __name__ == "__main__":
    main()
