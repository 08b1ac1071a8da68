"""The reorganised agents keep their numbers: short fixed-seed runs of DQN's defaults, C51
and Rainbow give the metrics recorded before value heads became strategies, to float32
rounding (``tests/bits_cases.py`` says why not to the last bit), and a run folder written
then still loads, evaluates the same and resumes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import qlearn
from tests.bits_cases import CASES, FIXTURE, differences, run_case

DATA = Path(__file__).parent / "data"


@pytest.mark.edge
@pytest.mark.parametrize("name", sorted(CASES))
def test_fixed_seed_metrics_are_unchanged(name):
    assert differences(run_case(name), json.loads(FIXTURE.read_text())[name]) == []


@pytest.mark.unit
def test_a_change_past_rounding_is_a_difference():
    row = {"step": 1024, "eval_return_mean": "40.0", "loss": "0.396862268447876"}
    assert differences([dict(row, loss="0.39686229825019836")], [row]) == []
    assert differences([dict(row, loss="0.3969")], [row]) == [
        "row 0 loss: 0.3969, recorded 0.396862268447876"]
    assert differences([dict(row, step=1025)], [row]) == ["row 0 step: 1025, recorded 1024"]
    assert differences([row, row], [row]) == ["2 rows, recorded 1"]


@pytest.mark.edge
def test_a_run_folder_written_before_loads_evaluates_and_resumes(tmp_path):
    run = tmp_path / "run"
    shutil.copytree(DATA / "rainbow_run_v0", run)
    expected = json.loads((DATA / "rainbow_run_v0_eval.json").read_text())
    loaded = qlearn.load(run)
    assert loaded.agent_config.distributional and loaded.agent_config.noisy_nets
    returns = qlearn.evaluate(run, episodes=expected["episodes"])
    assert returns.tolist() == expected["returns"]
    (run / "checkpoints" / "step_000000001024.ckpt").unlink()  # stopped at 512 of 1024
    again = qlearn.resume(run, tensorboard=False)
    assert again.metrics[-1]["step"] == 1024
