"""What the sweep tests check alike: two runs' metrics rows bit for bit, and a bad spec's
one-line refusal."""

from __future__ import annotations

import json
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


def refuses_in_one_line(tmp_path, capsys, data, message) -> None:
    """``qlearn sweep`` of spec ``data``: exit 2, one line naming the spec file and holding
    ``message``, no sweep folder."""
    from qlearn.cli import main

    path = tmp_path / "spec.json"
    path.write_text(json.dumps(data))
    out = tmp_path / "sweep"
    assert main(["sweep", str(path), "--out", str(out), "--no-progress"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"qlearn: error: {path}: ") and message in lines[0], lines
    assert not out.exists()
