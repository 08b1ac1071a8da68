"""benchmarks/rainbow.py, Rainbow's ablation as MinAtar suite jobs: each "dqn+<part>" job
is the DQN preset with exactly that part's fields changed, and its page is built from the
suite's result files (the suite's dqn and rainbow rows shared)."""

from __future__ import annotations

import dataclasses
import json

import pytest
from conftest import load_benchmark

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def ablation():
    return load_benchmark("rainbow")


def _changed(base, other) -> dict:
    """The fields of two agent configs that differ: name -> (base's, other's)."""
    a, b = dataclasses.asdict(base), dataclasses.asdict(other)
    return {name: (a[name], b[name]) for name in a if a[name] != b[name]}


def test_each_part_is_the_dqn_preset_with_only_that_part_changed(ablation):
    suite = ablation.minatar_suite
    dqn, dqn_train = suite.resolve("Breakout-MinAtar", "dqn", 1_000_000, 3)
    rainbow, _ = suite.resolve("Breakout-MinAtar", "rainbow", 1_000_000, 3)
    expected = {
        "double": {"double_q": (False, True)},
        "dueling": {"dueling": (False, True)},
        "per": {"prioritized_replay": (False, True),
                "priority_exponent": (dqn.priority_exponent, 0.5),
                "importance_exponent_start": (dqn.importance_exponent_start, 0.5),
                "importance_exponent_end": (dqn.importance_exponent_end, 0.5)},
        "n_step": {"n_step": (1, 3)},
        "c51": {"distributional": (False, True), "num_atoms": (dqn.num_atoms, 51),
                "v_min": (dqn.v_min, -100.0), "v_max": (dqn.v_max, 100.0)},
        "noisy": {"noisy_nets": (False, True), "noisy_sigma0": (dqn.noisy_sigma0, 0.5),
                  "epsilon_start": (1.0, 0.0), "epsilon_end": (0.1, 0.0),
                  "epsilon_schedule": ("linear", "constant")},
    }
    assert set(expected) == set(suite.PARTS)
    for part, fields in expected.items():
        config, train = suite.resolve("Breakout-MinAtar", f"dqn+{part}", 1_000_000, 3)
        want = {name: values for name, values in fields.items() if values[0] != values[1]}
        assert _changed(dqn, config) == want, part
        assert all(getattr(config, name) == getattr(rainbow, name) for name in fields)
        assert train == dqn_train  # the suite's budget, seeds, evaluation and preset
    # every job name of the ablation is a suite job; others are refused in one line
    assert suite.split_job("SpaceInvaders-MinAtar__dqn+c51") == ("SpaceInvaders-MinAtar",
                                                                "dqn+c51")
    with pytest.raises(SystemExit, match="unknown job 'Breakout-MinAtar__dqn\\+adam'"):
        suite.split_job("Breakout-MinAtar__dqn+adam")


def test_the_ablation_page_from_the_suites_result_files(ablation, tmp_path, capsys):
    suite = ablation.minatar_suite
    for variant, finals in (("dqn", [2.0, 4.0, 6.0]), ("rainbow", [8.0, 8.0, 8.0]),
                            ("dqn+per", [3.0, 4.0, 5.0])):
        header = {"kind": "header", "job": f"Breakout-MinAtar__{variant}", "commit": "abc",
                  "command": "cmd", "machine": {}, "wall_s": 10.0, "final_step": 100_000,
                  "settings": {"preset": "minatar", "num_eval_episodes": 32,
                               "eval_epsilon": 0.0, "repeat_action_probability": 0.1}}
        rows = [{"seed": seed, "step": 100_000, "eval_return_mean": value, "wall_s": 10.0}
                for seed, value in enumerate(finals)]
        suite.write_result(tmp_path / f"Breakout-MinAtar__{variant}.jsonl", header, rows)
    assert ablation.main(["--list", "--results-dir", str(tmp_path)]) == 0
    status = {row["job"]: row["status"] for row in map(json.loads,
                                                       capsys.readouterr().out.splitlines())}
    assert len(status) == len(ablation.GAMES) * (2 + len(suite.PARTS))
    assert status["Breakout-MinAtar__dqn+per"] == "done"
    assert status["SpaceInvaders-MinAtar__dqn+noisy"] == "missing"

    (tmp_path / "findings" / "rainbow").mkdir(parents=True)
    (tmp_path / "findings" / "Breakout-MinAtar.md").write_text("The suite's finding.\n")
    (tmp_path / "findings" / "rainbow" / "Breakout-MinAtar.md").write_text("PER's finding.\n")
    assert ablation.main(["--report", "--results-dir", str(tmp_path)]) == 0
    page = (tmp_path / "rainbow_ablation.md").read_text()
    assert page.startswith("# Rainbow's ablation on MinAtar\n")
    assert "| dqn+per | minatar | 100,000 | 4.00 | [" in page
    assert "| dqn+c51 | | | not run yet |" in page
    # over games, normalised by DQN's IQM (4): rainbow 2.0, dqn+per [0.75, 1, 1.25] -> 1.0
    assert "| rainbow | 2.00 | [2.00, 2.00] | 3 | 1 |" in page
    assert "| dqn+per | 1.00 | [" in page
    assert "](figures/rainbow_Breakout-MinAtar.png)\n\nPER's finding.\n" in page
    assert "The suite's finding." not in page
    assert [p.name for p in (tmp_path / "figures").iterdir()] == ["rainbow_Breakout-MinAtar.png"]


def test_unknown_games_and_variants_are_one_line_errors(ablation, capsys):
    with pytest.raises(SystemExit):
        ablation.main(["--list", "--variants", "dqn,dqn+adam"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--variants 'dqn,dqn+adam': unknown dqn+adam; allowed: dqn, rainbow, dqn+double" in err
    with pytest.raises(SystemExit):
        ablation.main(["--list", "--games", "Pong"])
    assert "allowed: Asterix-MinAtar," in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a smoke run's settings never land in the suite's folder
        ablation.main(["--total-steps", "2000"])
    assert "--results-dir of their own" in capsys.readouterr().err
