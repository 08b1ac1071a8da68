"""Trackers and the numbers they get: each head's |TD error| and the decaying step size by
hand; every chunk's training row (loss, |TD|, epsilon, step size, throughput) from each
loop, consistent with the evaluations' mean loss; a tracker object of the user's; W&B
(offline) and MLflow (a SQLite store) read back after a run and after its resume; bad
names refused in one line; no tracker library imported unless asked for."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import qlearn
from qlearn.core import value_heads
from qlearn.errors import ConfigError
from qlearn.experiment import trackers
from qlearn.experiment.run_folder import METRIC_COLUMNS, RunWriter

from conftest import load_benchmark

SHORT = dict(total_steps=1500, eval_period=500, checkpoint_period=500)


# ----- the numbers, by hand ---------------------------------------------------------------
@pytest.mark.unit
def test_each_head_gives_the_size_of_its_td_error_by_hand():
    actions = jnp.array([1, 0])
    # scalar: Q(s, a) = out[b, a]: |5 - 2| and |0 - 3|
    scalar = value_heads.ScalarHead().abs_td(jnp.array([[1.0, 2.0], [3.0, 4.0]]), actions,
                                             jnp.array([5.0, 0.0]))
    np.testing.assert_allclose(scalar, [3.0, 3.0])
    # categorical on atoms (-1, 0, 1): equal logits have mean 0; the targets' means are
    # 1 (all mass on +1) and -0.5 (half on -1, half on 0)
    head = value_heads.CategoricalHead(3, -1.0, 1.0)
    out = jnp.zeros((2, 2, 3))
    y = jnp.array([[0.0, 0.0, 1.0], [0.5, 0.5, 0.0]])
    np.testing.assert_allclose(head.abs_td(out, actions, y), [1.0, 0.5], atol=1e-6)
    # quantiles: Q is the mean of the taken action's quantiles, the target's their mean
    out = jnp.array([[[0.0, 2.0], [4.0, 6.0]], [[1.0, 1.0], [9.0, 9.0]]])
    y = jnp.array([[1.0, 2.0], [3.0, 5.0]])
    np.testing.assert_allclose(value_heads.QuantileHead(2).abs_td(out, actions, y),
                               [abs(1.5 - 5.0), abs(4.0 - 1.0)])


@pytest.mark.unit
def test_the_current_step_size_follows_the_linear_decay():
    from qlearn.agents import optimizers

    hp = {"learning_rate": jnp.float32(0.1), "adam_eps": jnp.float32(1e-8),
          "max_grad_norm": jnp.float32(10.0)}
    optimizer = optimizers.make(hp, decay=True, total_updates=4)
    params = {"w": jnp.zeros(2)}
    state = optimizer.init(params)
    rates = []
    for _ in range(3):
        rates.append(float(optimizers.current_rate(hp, state, True, 4)))
        _, state = optimizer.update({"w": jnp.ones(2)}, state, params)
    np.testing.assert_allclose(rates, [0.1, 0.075, 0.05], rtol=1e-6)
    assert float(optimizers.current_rate(hp, state)) == pytest.approx(0.1)  # no decay


@pytest.mark.unit
def test_rmsprop_is_the_centered_form_with_eps_outside_the_root():
    from qlearn.agents import optimizers

    hp = {"learning_rate": jnp.float32(0.1), "adam_eps": jnp.float32(0.01),
          "max_grad_norm": jnp.float32(np.inf)}
    optimizer = optimizers.make(hp, "rmsprop")
    params = jnp.array([1.0, -2.0])
    state = optimizer.init(params)
    for gradient in ([0.5, 1.0], [-0.2, 3.0]):
        updates, state = optimizer.update(jnp.array(gradient), state, params)
        params = params + updates
    # by hand: mean 0.05 g (step 1), 0.95 m + 0.05 g; mean square likewise of g^2;
    # step 0.1 g / (sqrt(mean square - mean^2) + 0.01)
    m1, v1 = 0.05 * np.array([0.5, 1.0]), 0.05 * np.array([0.25, 1.0])
    x = np.array([1.0, -2.0]) - 0.1 * np.array([0.5, 1.0]) / (np.sqrt(v1 - m1 ** 2) + 0.01)
    m2 = 0.95 * m1 + 0.05 * np.array([-0.2, 3.0])
    v2 = 0.95 * v1 + 0.05 * np.array([0.04, 9.0])
    x = x - 0.1 * np.array([-0.2, 3.0]) / (np.sqrt(v2 - m2 ** 2) + 0.01)
    np.testing.assert_allclose(np.asarray(params), x, rtol=1e-6)


@pytest.mark.unit
def test_a_chunks_training_metrics_are_its_own_updates():
    from qlearn.loops import skeleton

    book = skeleton.new_bookkeeping({}, jnp.zeros((1, 1)))
    book = skeleton.count_losses(book, {"loss": 6.0, "abs_td": 3.0}, 3)
    before = skeleton.update_totals(book)
    book = skeleton.count_losses(book, {"loss": 2.0, "abs_td": 1.0}, 2)
    metrics = skeleton.training_metrics(before, book)
    assert (float(metrics["train_loss"]), float(metrics["train_abs_td"]),
            float(metrics["updates"])) == (1.0, 0.5, 2.0)
    none = skeleton.training_metrics(skeleton.update_totals(book), book)
    assert math.isnan(float(none["train_loss"])) and float(none["updates"]) == 0


# ----- the rows a run gives its trackers -------------------------------------------------
class Recorder(trackers.Tracker):
    """A user's tracker: keeps what it is given."""

    name = "recorder"

    def __init__(self):
        self.config, self.run_dir, self.training, self.evaluations = None, None, [], []
        self.closed = False

    def start(self, config, run_dir, previous):
        self.config, self.run_dir = config, run_dir

    def log_training(self, rows):
        self.training.extend(rows)

    def log_evaluation(self, rows):
        self.evaluations.extend(rows)

    def close(self):
        self.closed = True
        if self.run_dir is not None:  # what it saw, for a test that cannot reach it
            counts = {"training": len(self.training), "evaluations": len(self.evaluations)}
            (Path(self.run_dir) / "recorded.json").write_text(json.dumps(counts))


def _check_training_rows(rows, evaluations, learning_starts):
    """Rows in step order with the loop's numbers; between two evaluations the chunks'
    losses, weighted by their updates, average to the evaluation's loss."""
    assert [r["step"] for r in rows] == sorted(r["step"] for r in rows)
    learned = [r for r in rows if r["step"] > learning_starts + 64]
    assert learned and all(np.isfinite(r["loss"]) and r["abs_td"] > 0 for r in learned)
    assert all(r["env_steps_per_s"] > 0 for r in rows)
    rates = [r["learning_rate"] for r in rows]  # constant, or decaying linearly to 0
    assert rates[0] > 0 and rates == sorted(rates, reverse=True)
    assert all(0 <= r["epsilon"] <= 1 for r in rows)
    assert any(r["updates_per_s"] > 0 for r in rows)
    start, checked = 0, 0
    for evaluation in evaluations:
        chunk = [r for r in rows if start < r["step"] <= evaluation["step"] and r["updates"]]
        if chunk:
            mean = sum(r["loss"] * r["updates"] for r in chunk) / sum(r["updates"] for r in chunk)
            assert mean == pytest.approx(evaluation["loss"], rel=1e-4)
            checked += 1
        start = evaluation["step"]
    assert checked >= 2


@pytest.mark.edge
@pytest.mark.parametrize("algo, env, options", [
    ("dqn", "CartPole-v1", {"learning_starts": 300}),
    ("dqn", "CartPole-v1", {"learning_starts": 300, "loop": "host"}),
    ("pqn", "CartPole-v1", {"num_envs": 4, "rollout_steps": 32}),
    ("qt_opt", "Pendulum-v1", {"learning_starts": 300, "batch_size": 32,
                               "cem_num_iterations": 1}),
])
def test_every_loop_gives_a_training_row_per_chunk(tmp_path, algo, env, options):
    recorder = Recorder()
    result = qlearn.train(algo, env=env, out=tmp_path / "run", track=recorder, preset="none",
                          **SHORT, **options)
    assert recorder.closed and recorder.config["train"]["env"] == env
    assert recorder.evaluations == result.metrics
    with open(tmp_path / "run" / "training.csv", newline="") as f:
        written = list(csv.DictReader(f))
    assert len(written) == len(recorder.training) > 0
    assert [float(r["loss"]) for r in written] == pytest.approx(
        [r["loss"] for r in recorder.training], nan_ok=True)
    _check_training_rows(recorder.training, result.metrics, options.get("learning_starts", 0))


@pytest.mark.unit
def test_a_reopened_run_keeps_its_training_rows_up_to_the_checkpoint(tmp_path):
    config = {"train": {"num_seeds": 1}}
    row = lambda step: {**{c: 1.0 for c in trackers.TRAINING_COLUMNS}, "seed": 0, "step": step}
    first = RunWriter(tmp_path, config, tensorboard=False)
    first.log_training([row(100), row(200), row(300)])
    first.close()
    again = RunWriter(tmp_path, config, tensorboard=False, rows=[], resumed_step=200)
    again.log_training([row(300)])
    again.close()
    with open(tmp_path / "training.csv", newline="") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [100, 200, 300]


@pytest.mark.edge
@pytest.mark.parametrize("track, message", [
    ("tensorbored", "track='tensorbored': one of ['mlflow', 'wandb'] or a module:Class path"),
    ("no_such_module:Tracker", "track='no_such_module:Tracker': cannot be imported"),
    (["wandb", "wandb"], "track='wandb': is given twice"),
    (object(), "a tracker needs log_training and log_evaluation methods"),
])
def test_a_bad_tracker_is_one_line_before_anything_is_written(tmp_path, track, message):
    with pytest.raises(ConfigError, match="^" + __import__("re").escape(message)
                       if isinstance(track, str) else message):
        qlearn.train("dqn", out=tmp_path / "run", track=track, total_steps=100)
    assert not (tmp_path / "run").exists()


@pytest.mark.edge
def test_a_missing_tracker_library_names_its_extra(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "mlflow" else real(name, *a))
    with pytest.raises(ConfigError, match=r"needs the mlflow package: pip install "
                                          r"'qlearn\[mlflow\]'"):
        trackers.resolve("mlflow")


@pytest.mark.edge
def test_the_cli_refuses_a_bad_tracker_in_one_line(run_cli, tmp_path):
    code, _, err = run_cli(["train", "--track", "tensorbored", "--out", tmp_path / "run"])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--track='tensorbored'" in err and not (tmp_path / "run").exists()


@pytest.mark.edge
def test_the_cli_takes_a_tracker_by_its_import_path(run_cli, tmp_path):
    code, _, err = run_cli(["train", "--total-steps", "600", "--eval-period", "300",
                            "--learning-starts", "200", "--no-progress", "--no-tensorboard",
                            "--track", "tests.test_trackers:Recorder", "--out", tmp_path / "run"])
    assert code == 0, err
    recorded = json.loads((tmp_path / "run" / "recorded.json").read_text())
    assert recorded["evaluations"] == 2 and recorded["training"] > 0
    assert not (tmp_path / "run" / "tb").exists()


# ----- W&B and MLflow, offline, read back ------------------------------------------------
def _wandb_history(run_dir: Path) -> tuple[set, list[dict]]:
    """(the run ids, every logged row) of the W&B files of a run folder."""
    module = load_benchmark("wandb_file")
    return module.history(run_dir / "wandb")


def _resume_from_first_checkpoint(run: Path, **options):
    """Resume ``run`` from its first checkpoint (the later ones deleted)."""
    for path in sorted((run / "checkpoints").glob("step_*.ckpt"))[1:]:
        path.unlink()
    return qlearn.resume(run, tensorboard=False, **options)


@pytest.mark.edge
def test_wandb_offline_gets_the_config_every_chunk_and_evaluation_and_the_resume(
        tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "run"
    result = qlearn.train("dqn", env="CartPole-v1", out=run, track="wandb", tensorboard=False,
                          learning_starts=300, **SHORT)
    ids, rows = _wandb_history(run)
    [run_id] = ids
    assert json.loads((run / "trackers.json").read_text()) == {"wandb": {"id": run_id}}
    training = [r for r in rows if "train/loss" in r]
    evaluations = [r for r in rows if "eval_return_mean" in r]
    assert [r["env_step"] for r in evaluations] == [m["step"] for m in result.metrics]
    assert [r["eval_return_mean"] for r in evaluations] == pytest.approx(
        [m["eval_return_mean"] for m in result.metrics])
    with open(run / "training.csv", newline="") as f:
        logged = [r for r in csv.DictReader(f) if r["loss"] != "nan"]
    assert [r["train/loss"] for r in training] == pytest.approx([float(r["loss"])
                                                                 for r in logged])
    assert all({"train/abs_td", "train/epsilon", "train/learning_rate",
                "train/env_steps_per_s", "train/updates_per_s"} <= set(r) for r in training)
    # the resumed run goes on in the same W&B run (its id kept in trackers.json)
    _resume_from_first_checkpoint(run)
    ids, rows = _wandb_history(run)
    assert ids == {run_id} and len(list((run / "wandb").glob("offline-run-*"))) == 2


@pytest.mark.edge
def test_mlflow_gets_the_config_as_parameters_and_the_metrics_by_env_step(
        tmp_path, monkeypatch):
    pytest.importorskip("mlflow")
    from mlflow.tracking import MlflowClient

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.chdir(tmp_path)  # its artifacts' default folder
    run = tmp_path / "run"
    result = qlearn.train("dqn", env="CartPole-v1", out=run, track=["mlflow"],
                          learning_starts=300, **SHORT)
    run_id = json.loads((run / "trackers.json").read_text())["mlflow"]["run_id"]
    client = MlflowClient()
    logged = client.get_run(run_id)
    assert logged.info.status == "FINISHED" and logged.info.run_name == "run"
    assert logged.data.params["agent.learning_rate"] == str(result.agent_config.learning_rate)
    assert logged.data.params["train.env"] == "CartPole-v1"
    history = client.get_metric_history(run_id, "eval_return_mean")
    assert [(m.step, m.value) for m in history] == [
        (m["step"], pytest.approx(m["eval_return_mean"])) for m in result.metrics]
    steps = [m.step for m in client.get_metric_history(run_id, "train/abs_td")]
    assert steps and steps == sorted(steps) and steps[-1] == result.metrics[-1]["step"]
    _resume_from_first_checkpoint(run)
    assert client.get_run(run_id).info.status == "FINISHED"
    assert len(client.get_metric_history(run_id, "eval_return_mean")) > len(history)
    assert len(client.search_runs([logged.info.experiment_id])) == 1


@pytest.mark.edge
def test_tensorboard_gets_the_training_scalars_of_each_seed(tmp_path):
    from tests.test_resume import _visible_scalars

    qlearn.train("dqn", env="CartPole-v1", out=tmp_path / "run", seeds=2,
                 learning_starts=300, **SHORT)
    with open(tmp_path / "run" / "training.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for seed in (0, 1):
        shown = _visible_scalars(tmp_path / "run" / "tb" / f"seed_{seed}", "train/epsilon")
        assert [step for step, _ in shown] == [int(r["step"]) for r in rows
                                               if r["seed"] == str(seed)]


@pytest.mark.edge
def test_no_tracker_library_is_imported_unless_asked_for(tmp_path):
    code = ("import sys, qlearn; qlearn.train('dqn', total_steps=600, eval_period=300, "
            f"learning_starts=200, out={str(tmp_path / 'run')!r}); "
            "print(sorted(m for m in ('wandb', 'mlflow') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=600, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"
