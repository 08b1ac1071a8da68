"""Comparing the metrics rows of two runs bit for bit (tests of sweeps and backends)."""

from __future__ import annotations

import math

from qlearn.experiment.run_folder import METRIC_COLUMNS


def per_seed(rows):
    """The metrics of every evaluation of every seed, wall-clock time left out."""
    return sorted(tuple(float(r[c]) for c in METRIC_COLUMNS if c != "wall_s") for r in rows)


def same_rows(a, b):
    """Bit-for-bit equal metrics (NaN where the other has NaN)."""
    assert len(a) == len(b) and len(a) > 0
    for x, y in zip(per_seed(a), per_seed(b)):
        assert all((math.isnan(p) and math.isnan(q)) or p == q for p, q in zip(x, y)), (x, y)
