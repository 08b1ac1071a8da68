"""Ending a run early on purpose (issue #39, item 5): on_chunk returning False or raising
StopTraining, and --stop-at-return / --stop-patience; the folder says so, resume refuses,
and a resumed run keeps its rule and its streak. And an in-memory result saved as a run
folder (item 3)."""

import json
import os
import signal

import jax
import numpy as np
import pytest

import qlearn
from qlearn.errors import RunFolderError, TrainingInterrupted
from qlearn.experiment import driver, early_stop

from test_robustness import AGENT, TRAIN

pytestmark = pytest.mark.edge


def _rows(step, *returns):
    return [{"seed": i, "step": step, "eval_return_mean": r} for i, r in enumerate(returns)]


@pytest.mark.unit
def test_the_rule_needs_patience_evaluations_in_a_row_of_the_seed_mean():
    watch = early_stop.Watch(early_stop.StopRule(100.0, patience=2))
    for step, returns in [(1, (50, 60)), (2, (150, 60)), (3, (90, 90)), (4, (100, 100))]:
        watch.evaluated(_rows(step, *returns))
        assert watch.reason is None, step  # 105 then 90 breaks the streak
    watch.evaluated(_rows(5, 130, 90))
    assert watch.reason == "2 evaluation(s) in a row averaged >= 100"
    # a resumed run counts the evaluations it already has
    resumed = early_stop.Watch(early_stop.StopRule(100.0, patience=2),
                               rows=_rows(3, 90, 90) + _rows(4, 100, 100))
    assert resumed.streak == 1 and resumed.reason is None


@pytest.mark.unit
def test_on_chunk_ends_a_run_by_false_or_stop_training():
    assert early_stop.Watch(None, lambda rows: None).evaluated(_rows(1, 0)) is None
    watch = early_stop.Watch(None, lambda rows: False)
    watch.evaluated(_rows(1, 0))
    assert watch.reason == "on_chunk returned False"

    def enough(rows):
        raise qlearn.StopTraining("enough for today")

    watch = early_stop.Watch(None, enough)
    watch.evaluated(_rows(1, 0))
    assert watch.reason == "enough for today"


@pytest.mark.unit
@pytest.mark.parametrize("rule, field", [(early_stop.StopRule(float("nan")), "stop_at_return"),
                                         (early_stop.StopRule(1.0, 0), "stop_patience")])
def test_bad_rules_are_one_line_config_errors(rule, field):
    with pytest.raises(qlearn.ConfigError) as refused:
        rule.validate()
    assert refused.value.field == field


def test_on_chunk_false_ends_the_run_with_a_checkpoint_and_final_files(tmp_path):
    run = tmp_path / "run"
    result = qlearn.train(AGENT, out=run, tensorboard=False,
                          on_chunk=lambda rows: rows[0]["step"] < 400, **TRAIN)
    assert result.stopped_early == "on_chunk returned False"
    assert max(r["step"] for r in result.metrics) == 400
    assert [p.name for p in driver.checkpoint_files(run)] == ["step_000000000400.ckpt"]
    assert (run / "checkpoints" / "final.msgpack").exists()
    assert json.loads((run / "stopped.json").read_text()) == {
        "step": 400, "reason": "on_chunk returned False"}
    assert qlearn.load(run).stopped_early == "on_chunk returned False"
    with pytest.raises(RunFolderError, match="stopped early at step 400"):
        qlearn.resume(run)
    assert qlearn.evaluate(run, episodes=1).shape == (1, 1)


def test_a_resumed_run_keeps_its_rule_and_its_streak(tmp_path, run_cli):
    run = tmp_path / "run"

    def interrupt_at_400(rows):
        if rows[0]["step"] == 400:
            os.kill(os.getpid(), signal.SIGINT)

    # every evaluation reaches -1e9: patience 3 ends the run at the third, step 600
    with pytest.raises(TrainingInterrupted):
        qlearn.train(AGENT, out=run, tensorboard=False, on_chunk=interrupt_at_400,
                     stop_at_return=-1e9, stop_patience=3, **TRAIN)
    assert json.loads((run / "config.json").read_text())["stop"] == {
        "at_return": -1e9, "patience": 3}
    code, out, err = run_cli(["train", "--resume", run, "--no-progress"])
    assert code == 0, err
    assert "at step 600, stopped early: 3 evaluation(s) in a row averaged >= -1e+09" in out
    assert json.loads((run / "stopped.json").read_text())["step"] == 600


def test_stop_flags_on_the_command_line(tmp_path, run_cli):
    code, _, err = run_cli(["train", "--stop-patience", "2", "--out", tmp_path / "a"])
    assert code == 2 and err.strip() == "qlearn: error: --stop-patience=2: needs --stop-at-return"
    code, _, err = run_cli(["train", "--stop-at-return", "1", "--stop-patience", "0",
                            "--out", tmp_path / "a"])
    assert code == 2 and err.strip() == "qlearn: error: --stop-patience=0: must be an " \
        "integer >= 1", err
    code, _, err = run_cli(["train", "--resume", tmp_path / "a", "--stop-at-return", "1"])
    assert code == 2 and "cannot be combined with --resume" in err
    assert not (tmp_path / "a").exists()


def test_an_in_memory_result_saves_as_a_run_folder_load_and_evaluate_read(tmp_path, run_cli):
    result = qlearn.train(AGENT, **TRAIN)  # out=None: nothing written
    saved = result.save(tmp_path / "saved")
    assert saved.run_dir == tmp_path / "saved" and result.run_dir is None
    loaded = qlearn.load(tmp_path / "saved")
    for column in ("step", "seed", "eval_return_mean", "avg_max_q"):
        assert [r[column] for r in loaded.metrics] == \
            pytest.approx([r[column] for r in result.metrics]), column
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(result.params)):
        np.testing.assert_array_equal(a, b)
    obs = np.zeros(4, np.float32)
    assert loaded.policy()(obs) == result.policy()(obs)
    assert isinstance(loaded.policy()(obs), int)
    code, _, err = run_cli(["evaluate", tmp_path / "saved", "--episodes", "1"])
    assert code == 0, err
    with pytest.raises(RunFolderError, match="already holds a run"):
        result.save(tmp_path / "saved")
