"""How soon a command ends after Ctrl-C (issue 43: within 1 s of the signal, compiling
included; within 2 s during a chunk, the stop's checkpoint write aside).

Each case starts ``qlearn ...`` in a fresh process, waits until JAX is loaded and then
a delay more seconds (so that the signal lands while it compiles, or in a chunk),
sends SIGINT, and measures the seconds until the process has exited. Prints one JSON line
per try (case, delay, exit status, seconds to exit, the last stderr line) and one per case
(median and max seconds). A run that writes a checkpoint on the stop includes that write. Cases timed in a chunk
first run once untimed (interrupted after ``WARM_SECONDS``), so that their programs are
in the compilation cache and the delays land in training, not in compiling.

    python benchmarks/signals.py                        # every case, one try per delay
    python benchmarks/signals.py --cases cold-compile,minatar-chunk --tries 3
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time

# case -> (command line after "qlearn", delays after JAX loaded, fresh compilation cache?)
CASES = {
    "cold-compile": (["train", "--total-steps", "50000"], (0.5, 1.5, 3.0), True),
    "cartpole-chunk": (["train", "--total-steps", "2000000", "--checkpoint-period", "500000"],
                       (6.0, 8.0, 10.0), False),
    "minatar-chunk": (["train", "--env", "Breakout-MinAtar", "--total-steps", "100000",
                       "--buffer-size", "10000"], (12.0, 16.0, 20.0), False),
    "compare": (["compare", "--learning-rate", "1e-3,5e-4", "--seeds", "2", "--total-steps",
                 "30000"], (1.0, 5.0, 10.0, 14.0), False),
    "tabular": (["tabular", "--env", "GridWorld-10x10", "--total-steps", "2000000"],
                (0.5, 1.5, 3.0), False),
    "gridworld": (["gridworld", "--episodes", "2000"], (0.5, 1.5, 3.0), False),
}

WARM_SECONDS = 30.0


def _loaded(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/maps") as maps:
            return "jaxlib" in maps.read()
    except OSError:
        return False


def one(argv, delay: float, cold: bool) -> dict:
    folder = tempfile.mkdtemp(prefix="qlearn-signals-")
    env = dict(os.environ)
    if cold:
        env["QLEARN_CACHE_DIR"] = os.path.join(folder, "cache")
    proc = subprocess.Popen([sys.executable, "-m", "qlearn", *argv, "--out",
                             os.path.join(folder, "run")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=env)
    while proc.poll() is None and not _loaded(proc.pid):
        time.sleep(0.01)
    time.sleep(delay)
    if proc.poll() is not None:
        shutil.rmtree(folder, ignore_errors=True)
        return {"delay": delay, "finished_first": True}
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate()
    seconds = time.monotonic() - sent
    shutil.rmtree(folder, ignore_errors=True)
    lines = err.strip().splitlines()
    return {"delay": delay, "status": proc.returncode, "exit_s": round(seconds, 3),
            "last_line": lines[-1] if lines else ""}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--tries", type=int, default=1, help="tries per delay")
    args = parser.parse_args()
    for case in args.cases.split(","):
        argv, delays, cold = CASES[case]
        if not cold:
            one(argv, WARM_SECONDS, cold)  # fills the compilation cache
        times = []
        for delay in delays:
            for _ in range(args.tries):
                result = {"case": case, **one(argv, delay, cold)}
                print(json.dumps(result), flush=True)
                if "exit_s" in result:
                    times.append(result["exit_s"])
        if times:
            print(json.dumps({"case": case, "median_exit_s": statistics.median(times),
                              "max_exit_s": max(times), "tries": len(times)}), flush=True)


if __name__ == "__main__":
    main()
