"""Time to first output: the wall seconds of fresh processes that print help or import
qlearn (issue 18: ``qlearn --help`` and ``qlearn train --help`` under 1 s, ``import qlearn``
and ``import qlearn.api`` at most 0.3 s more than ``import jax`` alone). Each command runs
``--repeats`` times in a new interpreter, alternating with the others; prints one JSON
line per command (median and min seconds) and the ratios the goals name.

    python benchmarks/startup.py --repeats 7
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

SCRIPT = str(Path(sys.executable).with_name("qlearn"))
COMMANDS = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "qlearn --help": [SCRIPT, "--help"],
    "qlearn train --help": [SCRIPT, "train", "--help"],
    "qlearn tabular --help": [SCRIPT, "tabular", "--help"],
    "import jax": [sys.executable, "-c", "import jax"],
    "import qlearn": [sys.executable, "-c", "import qlearn"],
    "import qlearn.api": [sys.executable, "-c", "import qlearn.api"],
}


def wall(argv: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env={**os.environ, "JAX_PLATFORMS": "cpu"})
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    for argv in COMMANDS.values():  # warm the OS file cache once
        wall(argv)
    times = {name: [] for name in COMMANDS}
    for _ in range(args.repeats):
        for name, argv in COMMANDS.items():
            times[name].append(wall(argv))
    median = {name: statistics.median(t) for name, t in times.items()}
    for name, t in times.items():
        print(json.dumps({"command": name, "median_s": round(median[name], 3),
                          "min_s": round(min(t), 3), "repeats": len(t)}))
    print(json.dumps({
        "help_under_1s": max(median[name] for name in COMMANDS if name.endswith("--help")) < 1.0,
        "import_qlearn_minus_jax_s": round(median["import qlearn"] - median["import jax"], 3),
        "import_api_minus_jax_s": round(median["import qlearn.api"] - median["import jax"], 3),
        "load_avg_1min": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
