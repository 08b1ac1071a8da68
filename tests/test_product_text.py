"""The code, the README and the guides say what a thing does and why; the history of how
a figure moved (dates, machine loads, the work's own rounds) lives on one page only,
docs/benchmarks-history.md. docs/benchmarks.md keeps one current row per measurement and
is held to a stricter pattern still: no issue numbers, commits or days either."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOK = re.compile(r"\bsessions? \d|\bissues? #?\d|\b(earlier|this|next) session\b|"
                      r"20\d\d-[01]\d-[0-3]\d|\b(slow|fast|noisy|normal) day\b|"
                      r"alternating pairs|\bload (average )?\d+(\.\d+)?\b", re.I)
PRODUCT_TEXT = [ROOT / "README.md", *sorted((ROOT / "src" / "qlearn").rglob("*.py")),
                *sorted((ROOT / "docs").glob("*/*.md")), ROOT / "docs" / "index.md"]


@pytest.mark.unit
def test_the_pattern_finds_notebook_lines():
    found = [bool(NOTEBOOK.search(line)) for line in (
        "measured 2026-12-18 on a slow day", "(session 6, same machine)", "load 1.5",
        "load average 3-13", "the defaults start at 1,000 since session 14",
        "a load of work", "the run's load_state")]
    assert found == [True, True, True, True, True, False, False]


@pytest.mark.unit
def test_code_readme_and_guides_carry_no_lab_notebook():
    lines = [f"{path.relative_to(ROOT)}:{number}: {line.strip()[:100]}"
             for path in PRODUCT_TEXT
             if path.parent.name not in ("reference", "results")
             for number, line in enumerate(path.read_text().splitlines(), 1)
             if NOTEBOOK.search(line)]
    assert lines == []


BENCHMARKS = ROOT / "docs" / "benchmarks.md"
# what a product page of figures leaves to the history page, beyond NOTEBOOK: the work's
# issue numbers and commits, the day or the machine's mood, "before/until/since" a change
NARRATIVE = re.compile(r"\bissues? \d+|\bsessions?\b|\bload\b|\b(today|yesterday|that day)\b|"
                       r"\b(January|February|March|April|May|June|July|August|September|"
                       r"October|November|December) 20\d\d\b|"
                       r"\b(slow|slower|fast|faster|noisy|busy|idle) (day|machine)\b|"
                       r"\b(before|until|since) (the|it|this|then)\b|"
                       r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", re.I)


@pytest.mark.unit
def test_the_narrative_pattern():
    found = [bool(NARRATIVE.search(line)) for line in (
        "measured before issue 15 changed the defaults", "at 624c415: median",
        "a slower machine again", "load 0.6", "December 2026", "since the init change",
        "median 2.63 s warm, 10.2 s cold", "a 1M-transition buffer: 3.2 GB in 46 s",
        "`python benchmarks/defaults.py --only 19 --seed 1000`", "loads the executables")]
    assert found == [True, True, True, True, True, True, False, False, False, False]


@pytest.mark.unit
def test_the_benchmarks_page_keeps_current_figures_only():
    lines = [f"docs/benchmarks.md:{number}: {line.strip()[:100]}"
             for number, line in enumerate(BENCHMARKS.read_text().splitlines(), 1)
             if NOTEBOOK.search(line) or NARRATIVE.search(line)]
    assert lines == []
