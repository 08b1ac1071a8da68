"""A MinAtar suite job trained with one change, to test a finding's explanation.

A finding beside the suite's tables (``benchmarks/results/minatar/findings/``) that names a
cause is checked by training the suite's own job (``minatar_suite.resolve``: the preset,
1M env steps, 3 seeds, an evaluation every 50k) with that one thing changed. The result
file goes to ``benchmarks/results/minatar/diagnostics/<change>/<job>.jsonl``, in the
suite's format, apart from the suite's own files; a stopped job resumes as the suite's do.

Changes:

* ``input-255``: the MinAtar CNN divides its observations by 255 before its first layer,
  as purejaxql's ``QNetwork`` does. MinAtar's observations are 0/1 grids, so its first
  layer then sees 0 or 1/255; qlearn's network takes them as they are.

    python benchmarks/minatar_diagnose.py --change input-255 --jobs Asterix-MinAtar__pqn
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import minatar_suite  # noqa: E402

DIAGNOSTICS = minatar_suite.RESULTS / "diagnostics"


def input_255() -> None:
    """Every MinAtar CNN built from here on divides its input by 255 first."""
    import flax.linen as nn
    import jax.numpy as jnp

    from qlearn.networks import catalog, cnn

    class InputOver255(cnn.MinAtarQNetwork):
        @nn.compact
        def __call__(self, obs, train: bool = False, fractions=None):
            return super().__call__(obs.astype(jnp.float32) / 255.0, train, fractions)

    catalog.MinAtarQNetwork = InputOver255


CHANGES = {"input-255": input_255}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--change", required=True, choices=sorted(CHANGES))
    parser.add_argument("--jobs", nargs="+", required=True,
                        help="suite jobs, game__algo (minatar_suite.py --list)")
    args = parser.parse_args(argv)
    for job in args.jobs:
        minatar_suite.split_job(job)  # an unknown job: one line, before anything trains
    CHANGES[args.change]()
    folder = DIAGNOSTICS / args.change
    folder.mkdir(parents=True, exist_ok=True)
    status = 0
    for job in args.jobs:
        if (folder / f"{job}.jsonl").exists():
            print(json.dumps({"job": job, "skipped": "result file exists"}), flush=True)
            continue
        command = f"python benchmarks/minatar_diagnose.py --change {args.change} --jobs {job}"
        status = status or minatar_suite.run_job(job, folder, minatar_suite.TOTAL_STEPS,
                                                 minatar_suite.SEEDS, command)
    return status


if __name__ == "__main__":
    sys.exit(main())
