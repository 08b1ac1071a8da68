"""Writes the documentation's tables that are generated from the code: the algorithms
(``qlearn.agents.algorithms.markdown``), the refused option combinations
(``qlearn.agents.refusals.markdown``) and the columns of metrics.csv and training.csv
(``qlearn.experiment.run_folder.METRIC_COLUMNS``, ``qlearn.experiment.trackers
.TRAINING_COLUMNS``), each between its markers in a page.

    python docs/make_tables.py          # rewrite the pages
    python docs/make_tables.py --check  # exit 1 if a page is out of date (tests do this)
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent


def tables() -> dict[str, tuple[Path, str]]:
    """Marker name -> (page, its generated text)."""
    from qlearn.agents import algorithms, refusals
    from qlearn.experiment.run_folder import METRIC_COLUMNS
    from qlearn.experiment.trackers import TRAINING_COLUMNS

    listed = lambda names: ", ".join(f"`{name}`" for name in names) + "\n"
    return {"algorithms": (DOCS / "howto" / "choose-algorithm.md", algorithms.markdown()),
            "refusals": (DOCS / "guide" / "options.md", refusals.markdown()),
            "metrics": (DOCS / "howto" / "run-folder.md", listed(METRIC_COLUMNS)),
            "training": (DOCS / "howto" / "run-folder.md", listed(TRAINING_COLUMNS))}


def render(text: str, name: str, table: str) -> str:
    """``text`` with the block between ``<!-- generated: NAME -->`` and
    ``<!-- end generated: NAME -->`` replaced by ``table``."""
    pattern = re.compile(rf"(<!-- generated: {name} -->\n).*?(<!-- end generated: {name} -->)",
                         re.S)
    if not pattern.search(text):
        raise SystemExit(f"no markers for {name!r}")
    return pattern.sub(lambda m: m.group(1) + table + m.group(2), text)


def main() -> int:
    stale = []
    for name, (page, table) in tables().items():
        text = page.read_text()
        new = render(text, name, table)
        if new != text:
            stale.append(str(page.relative_to(DOCS)))
            if "--check" not in sys.argv:
                page.write_text(new)
    if stale:
        print(("out of date: " if "--check" in sys.argv else "wrote: ") + ", ".join(stale))
    return 1 if stale and "--check" in sys.argv else 0


if __name__ == "__main__":
    sys.exit(main())
