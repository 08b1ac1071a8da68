"""Rainbow's ablation on MinAtar: the DQN preset with one part of rainbow-minatar's at a time.

    python benchmarks/rainbow.py --list                  # which jobs are done / missing
    python benchmarks/rainbow.py                         # every missing job, both games
    python benchmarks/rainbow.py --games Breakout-MinAtar --variants dqn+per,dqn+c51
    python benchmarks/rainbow.py --report                # docs/results/rainbow_ablation.md
    python benchmarks/rainbow.py --total-steps 20000 --seeds 2 --variants dqn,dqn+per \\
        --games Breakout-MinAtar --results-dir /tmp/ablation-smoke        # a smoke run

Variants: "dqn" (the ``minatar`` preset), "rainbow" (``rainbow-minatar``) and "dqn+<part>",
the ``minatar`` preset with one part of rainbow-minatar's, at that preset's values:
"double" (Double DQN), "dueling", "per" (prioritised replay, alpha 0.5, beta 0.5),
"n_step" (n = 3), "c51" (51 atoms on [-100, 100]) and "noisy" (noisy nets; epsilon 0, so
the noise alone explores). Each (game, variant) is a MinAtar suite job
(``minatar_suite.py``: 1M env steps, 3 vmapped seeds, 32 greedy episodes every 50k,
resumable, one result file ``<game>__<variant>.jsonl``) in the suite's own folder, so
"dqn" and "rainbow" are the suite's rows, trained once for both pages.

The default games are Breakout and SpaceInvaders: DQN learns both within 1M env steps, so
a part's return divided by DQN's (the page's aggregate) is a ratio of two learned
policies, not of noise around zero (Freeway, Asterix and Seaquest at this budget).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import minatar_report  # noqa: E402
import minatar_suite  # noqa: E402

GAMES = ("Breakout-MinAtar", "SpaceInvaders-MinAtar")
VARIANTS = ("dqn", "rainbow", *minatar_suite.ABLATION)
DOC = minatar_suite.ROOT / "docs" / "results" / "rainbow_ablation.md"
INTRO = (
    "Rainbow's parts one at a time on DQN (Obando-Ceron & Castro 2021 ran this ablation on "
    "MinAtar): each `dqn+<part>` row is the `minatar` preset with that one part of "
    "`rainbow-minatar`'s, at that preset's values; `dqn` and `rainbow` are the MinAtar "
    "suite's own rows. Every job is a suite job: 1M env steps, 3 seeds vmapped in one "
    "program, 32 greedy episodes every 50k env steps, the final return of a seed the mean "
    "of its last evaluation, IQM and 95% percentile-bootstrap interval over seeds. "
    f"{minatar_report.WALL_SECONDS} Reproduce with `python benchmarks/rainbow.py` (the "
    "jobs without a result file), then `python benchmarks/rainbow.py --report`.")


def split_list(parser: argparse.ArgumentParser, flag: str, value: str, allowed) -> list[str]:
    """A comma-separated option's items, each one of ``allowed`` (else a one-line error)."""
    items = [item for item in value.split(",") if item]
    unknown = [item for item in items if item not in allowed]
    if unknown or not items:
        parser.error(f"{flag} {value!r}: unknown {', '.join(unknown) or '(empty)'}; "
                     f"allowed: {', '.join(allowed)}")
    return items


def write_report(results_dir: Path, doc: Path, games=GAMES) -> dict:
    """The ablation's page and figures (``rainbow_<game>.png``) from the result files;
    a game's findings are ``results_dir/findings/rainbow/<game>.md``."""
    return minatar_report.write(results_dir, doc, doc.parent / "figures", games, VARIANTS,
                                reference="dqn", title="Rainbow's ablation on MinAtar",
                                intro=INTRO, name="rainbow",
                                findings_dir=results_dir / "findings" / "rainbow",
                                published=minatar_suite.PUBLISHED)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", default=",".join(GAMES),
                        help=f"comma-separated, of {', '.join(minatar_suite.GAMES)}")
    parser.add_argument("--variants", default=",".join(VARIANTS),
                        help=f"comma-separated, of {', '.join(VARIANTS)}")
    minatar_suite.add_run_options(parser)
    parser.add_argument("--doc", type=Path, default=None,
                        help="results page (default: docs/results/rainbow_ablation.md for "
                             "the suite's folder, else RESULTS_DIR/rainbow_ablation.md)")
    args = parser.parse_args(argv)
    games = split_list(parser, "--games", args.games, minatar_suite.GAMES)
    variants = split_list(parser, "--variants", args.variants, VARIANTS)
    results_dir, real = minatar_suite.checked_results_dir(parser, args)
    jobs = [f"{game}__{variant}" for game in games for variant in variants]
    if args.list:
        minatar_suite.print_list(results_dir, jobs)
        return 0
    if args.report:
        doc = args.doc or (DOC if real else results_dir / "rainbow_ablation.md")
        summary = write_report(results_dir, doc, games)
        print(json.dumps({"report": str(doc), "jobs_done": sum(
            len(per_game) for per_game in summary["games"].values())}))
        return 0
    results_dir.mkdir(parents=True, exist_ok=True)
    return minatar_suite.run_jobs(jobs, results_dir, args.total_steps, args.seeds,
                                  minatar_suite.command_line(argv), args.workers)


if __name__ == "__main__":
    sys.exit(main())
