"""Runs that survive: exact resume, clean interruption, divergence, refused checkpoints."""

import math
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import qlearn
from qlearn.errors import RunFolderError, TrainingDiverged, TrainingInterrupted
from qlearn.experiment import checkpoint, driver
from qlearn.experiment.configs import configs_from_dict
from qlearn.experiment.run_folder import read_config, read_metrics
from qlearn.loops import jax_native

pytestmark = pytest.mark.edge

# Short CartPole runs: iterations of 4 env steps, a checkpoint every 500 steps, learning
# from step 1500, target copies every 1000 steps.
AGENT = qlearn.DQNConfig(hidden_sizes=(16,), batch_size=32, buffer_size=2_000,
                         learning_starts=1_500, train_period=4, target_update_period=1_000,
                         epsilon_decay_steps=2_000)
TRAIN = dict(env="CartPole-v1", seeds=2, total_steps=4_000, eval_period=1_000,
             checkpoint_period=500, num_envs=4, num_eval_episodes=3, num_heldout_states=16)


def _comparable_rows(rows):
    """Rows without wall_s, NaN written as a string so that equal NaNs compare equal."""
    return [{k: ("nan" if isinstance(v, float) and math.isnan(v) else v)
             for k, v in r.items() if k != "wall_s"} for r in rows]


def _assert_same_params(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return qlearn.train(AGENT, out=tmp_path_factory.mktemp("whole") / "run", **TRAIN)


@pytest.mark.parametrize("stop_at", [1_000, 2_000, 3_000],
                         ids=["inside-learning-starts", "right-after-a-target-update", "late"])
def test_resume_after_interruption_is_bit_identical(tmp_path, uninterrupted, stop_at):
    out = tmp_path / "run"

    def interrupt_at(rows):
        if rows[0]["step"] == stop_at:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(TrainingInterrupted) as stopped:
        qlearn.train(AGENT, out=out, on_chunk=interrupt_at, **TRAIN)
    assert stopped.value.step == stop_at and stopped.value.signum == signal.SIGINT
    assert stopped.value.checkpoint.name == f"step_{stop_at:012d}.ckpt"
    resumed = qlearn.resume(out)
    _assert_same_params(resumed.params, uninterrupted.params)
    _assert_same_params(resumed.best_params, uninterrupted.best_params)
    assert _comparable_rows(resumed.metrics) == _comparable_rows(uninterrupted.metrics)
    # metrics.csv holds each evaluation exactly once, as the uninterrupted run's does
    on_disk = [r for r in qlearn.load(out).metrics]
    assert [(r["seed"], r["step"]) for r in on_disk] == [
        (r["seed"], r["step"]) for r in uninterrupted.metrics]


def test_same_config_and_seed_give_the_same_results(uninterrupted):
    again = qlearn.train(AGENT, **TRAIN)
    _assert_same_params(again.params, uninterrupted.params)
    assert _comparable_rows(again.metrics) == _comparable_rows(uninterrupted.metrics)


def test_only_the_newest_checkpoints_are_kept(uninterrupted):
    kept = sorted(p.name for p in (uninterrupted.run_dir / "checkpoints").glob("step_*.ckpt"))
    assert kept == ["step_000000003000.ckpt", "step_000000003500.ckpt",
                    "step_000000004000.ckpt"]


def test_injected_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path):
    out = tmp_path / "run"
    config = qlearn.DQNConfig(hidden_sizes=(8,), learning_rate=1e30, max_grad_norm=math.inf,
                              learning_starts=600, buffer_size=500, batch_size=16,
                              train_period=4)
    with pytest.raises(TrainingDiverged) as diverged:
        qlearn.train(config, env="Probe-TimeLimit", out=out, total_steps=20_000,
                     eval_period=1_000, checkpoint_period=500, num_envs=4)
    error = diverged.value
    assert error.step > 600 and "became NaN or infinite" in str(error)
    assert error.checkpoint is not None and error.checkpoint.exists()
    assert f"step {error.step}" in str(error)
    trainer = jax_native.JaxNativeTrainer(config, _train_config_of(out))
    for path in (out / "checkpoints").glob("step_*.ckpt"):
        runner, header = checkpoint.load(path, trainer.state_template())
        assert header["step"] < error.step
        assert all(np.isfinite(np.asarray(leaf)).all()
                   for leaf in jax.tree_util.tree_leaves(runner.agent.params))


def _train_config_of(run_dir):
    return configs_from_dict(read_config(run_dir), run_dir)[1]


@pytest.mark.parametrize("damage", ["truncate", "flip-a-bit", "bad-magic"])
def test_damaged_checkpoints_are_refused(tmp_path, uninterrupted, damage):
    source = sorted((uninterrupted.run_dir / "checkpoints").glob("step_*.ckpt"))[-1]
    data = bytearray(source.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip-a-bit":
        data[len(data) // 2] ^= 0x10
    else:
        data[:8] = b"GARBAGE!"
    broken = tmp_path / source.name
    broken.write_bytes(bytes(data))
    trainer = jax_native.JaxNativeTrainer(AGENT, uninterrupted.train_config)
    with pytest.raises(RunFolderError, match="corrupt checkpoint|not a qlearn checkpoint"):
        checkpoint.load(broken, trainer.state_template())


def test_checkpoint_of_another_config_is_refused(tmp_path, uninterrupted):
    import json
    import shutil

    run = tmp_path / "run"
    shutil.copytree(uninterrupted.run_dir, run)
    config = json.loads((run / "config.json").read_text())
    config["agent"]["hidden_sizes"] = [32]
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(RunFolderError, match="does not match this run's configuration"):
        qlearn.resume(run)
    config["agent"]["hidden_sizes"] = [16]
    config["agent"]["gamma"] = 0.5  # same shapes, different config
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(RunFolderError, match="written for another configuration"):
        qlearn.resume(run)


def test_corrupt_metrics_file_is_a_clear_error(tmp_path):
    (tmp_path / "metrics.csv").write_text("this,is\nnot,metrics\n")
    with pytest.raises(RunFolderError, match="not a qlearn metrics file"):
        read_metrics(tmp_path)


# ----- the command line, with real signals -------------------------------------------------
def _start(out, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "qlearn.cli", "train", "--total-steps", "50000000",
         "--checkpoint-period", "2000", "--hidden-sizes", "16", "--no-progress",
         "--out", str(out), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(out, proc, timeout=240):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list((out / "checkpoints").glob("step_*.ckpt")) and proc.poll() is None:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    proc.kill()
    raise AssertionError("no checkpoint appeared")


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_writes_a_checkpoint_and_exits_with_its_code(tmp_path, sig, code):
    out = tmp_path / "run"
    proc = _start(out)
    _wait_for_checkpoint(out, proc)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stderr
    assert f"resume with: qlearn train --resume {out}" in stderr
    latest = checkpoint.latest_checkpoint(out)
    header = checkpoint.read_header(latest)
    steps = [r["step"] for r in read_metrics(out)]
    assert steps and max(steps) <= header["step"] and header["rows"]


def test_sigkill_leaves_a_loadable_checkpoint_and_metrics(tmp_path):
    out = tmp_path / "run"
    proc = _start(out)
    _wait_for_checkpoint(out, proc)
    time.sleep(1.0)
    proc.kill()
    proc.communicate(timeout=60)
    agent_config, train_config = configs_from_dict(read_config(out), out)
    trainer = jax_native.JaxNativeTrainer(agent_config, train_config)
    runner, header = checkpoint.load(checkpoint.latest_checkpoint(out),
                                     trainer.state_template())
    assert int(runner.step[0]) == header["step"] > 0
    assert len(read_metrics(out)) >= len(header["rows"])


def test_divergence_on_the_command_line_is_one_line_and_exit_1(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "qlearn.cli", "train", "--env", "Probe-TimeLimit",
         "--learning-rate", "1e30", "--max-grad-norm", "inf", "--hidden-sizes", "8",
         "--learning-starts", "600", "--buffer-size", "500", "--batch-size", "16",
         "--train-period", "4", "--num-envs", "4", "--total-steps", "20000",
         "--eval-period", "1000", "--checkpoint-period", "500", "--no-progress",
         "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "training diverged at step" in lines[0], proc.stderr
    assert "the last good checkpoint is" in lines[0]


def _visible_scalars(folder, tag):
    """[(step, value)] of ``tag`` as TensorBoard shows a seed's logs: its event files in
    order, a SessionLog START at step s hiding the earlier events whose step is >= s."""
    from tensorboardX.proto import event_pb2

    shown = []
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):  # TFRecord: u64 length, u32 crc, payload, u32 crc
            length = int.from_bytes(data[i:i + 8], "little")
            event = event_pb2.Event.FromString(data[i + 12:i + 12 + length])
            i += 16 + length
            if event.HasField("session_log") and event.session_log.status == 1:  # START
                shown = [(step, value) for step, value in shown if step < event.step]
            shown += [(event.step, v.simple_value) for v in event.summary.value if v.tag == tag]
    return shown


def test_a_reopened_run_hides_the_tensorboard_events_after_its_checkpoint(tmp_path):
    # The interrupted process logged steps 100-300; its checkpoint held the row of step
    # 100; the resumed run logs 200 and 300 again, with other values. TensorBoard must show
    # each step once, with the resumed run's values.
    from qlearn.experiment.run_folder import METRIC_COLUMNS, RunWriter

    config = {"train": {"num_seeds": 1}}
    row = lambda step, value: {**{c: value for c in METRIC_COLUMNS}, "seed": 0, "step": step}
    first = RunWriter(tmp_path, config, rows=None)
    first.append([row(100, 1.0), row(200, 2.0), row(300, 3.0)])
    first.close()
    time.sleep(1.1)  # a new event file name (tensorboardX names them by the second)
    resumed = RunWriter(tmp_path, config, rows=[row(100, 1.0)])
    resumed.append([row(200, 20.0), row(300, 30.0)])
    resumed.close()
    assert _visible_scalars(tmp_path / "tb" / "seed_0", "eval_return_mean") == [
        (100, 1.0), (200, 20.0), (300, 30.0)]
    assert [r["step"] for r in read_metrics(tmp_path)] == [100, 200, 300]
