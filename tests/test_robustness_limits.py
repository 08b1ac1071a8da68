"""Runs that nothing can break (issue #20), continued: counts the compiled program cannot
hold, runs too big for memory, runs that cannot learn, NumPy integers, and signals
(Ctrl-C while the command starts; chunks split so that a signal never waits long)."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

import qlearn
from qlearn.errors import INT32_MAX, ConfigError, QlearnWarning, TrainingInterrupted
from qlearn.experiment import preflight, sweep as sweeps
from qlearn.experiment.configs import make_configs
from qlearn.experiment.run_folder import config_dict
from qlearn.loops import jax_native, skeleton
from qlearn.loops.train_config import TrainConfig

from test_robustness import AGENT, FLAGS, TRAIN, _one_error_line, _same_params

pytestmark = pytest.mark.edge


# ----- 4. bounds -----------------------------------------------------------------------------
@pytest.mark.parametrize("flag, value", [
    ("--total-steps", "10000000000000"), ("--epsilon-decay-steps", "3000000000"),
    ("--target-update-period", "3000000000"), ("--learning-starts", "3000000000"),
    ("--num-eval-episodes", "3000000000"), ("--buffer-size", str(2**31)),
    ("--seed", "100000000000000000000")])
def test_counts_beyond_int32_are_refused_before_anything_is_written(run_cli, tmp_path, flag,
                                                                    value):
    out = tmp_path / "run"
    code, _, err = run_cli(["train", flag, value, "--out", out])
    line = _one_error_line(err, code)
    assert line.startswith(f"qlearn: error: {flag}={int(value)!r}: must be an integer <= "
                           f"{INT32_MAX}")
    assert not out.exists()


def test_a_run_whose_last_step_overflows_the_step_counter_is_refused():
    with pytest.raises(ConfigError, match="int32 step counter") as refused:
        make_configs(None, total_steps=INT32_MAX, eval_period=INT32_MAX,
                     checkpoint_period=INT32_MAX, num_envs=16)
    assert refused.value.field == "total_steps"
    make_configs(None, total_steps=INT32_MAX - 15, eval_period=INT32_MAX,
                 checkpoint_period=INT32_MAX, num_envs=16)  # ends at INT32_MAX - 15 + 15


def test_a_million_and_one_evaluations_are_refused():
    with pytest.raises(ConfigError) as refused:
        make_configs(None, total_steps=1_000_001 * 16, eval_period=16)
    assert refused.value.field == "eval_period" and "at most 1000000" in str(refused.value)
    make_configs(None, total_steps=1_000_000 * 16, eval_period=16)


def test_a_run_too_big_for_memory_is_refused_with_its_estimate(run_cli, tmp_path):
    out = tmp_path / "run"
    code, _, err = run_cli(["train", "--hidden-sizes", "99999999999999", "--out", out,
                            "--no-progress"])
    line = _one_error_line(err, code)
    assert "the run's state needs about" in line and "GiB" in line
    assert not out.exists()


def test_the_memory_estimate_counts_replay_and_networks():
    agent, train = make_configs(dataclasses.replace(AGENT, buffer_size=1_000),
                                **{k: v for k, v in TRAIN.items() if k != "seeds"},
                                num_seeds=2)
    parts = preflight.state_bytes(jax_native.make_trainer(agent, train))
    # CartPole: 4 float32 observations twice per slot, and more per transition
    assert parts["buffer"] >= 2 * 1_000 * 2 * 4 * 4
    trainer = jax_native.make_trainer(agent, train)
    preflight.check_memory(trainer, limit=(10 * sum(parts.values()), "memory"))
    with pytest.raises(qlearn.errors.ResourceError, match="needs about"):
        preflight.check_memory(trainer, limit=(sum(parts.values()), "memory"))


def test_runs_that_cannot_learn_warn_and_others_do_not():
    never = dataclasses.replace(AGENT, learning_starts=800)
    with pytest.warns(QlearnWarning, match="before its first gradient step"):
        preflight.warn_cannot_learn(never, TrainConfig(total_steps=800))
    with pytest.warns(QlearnWarning, match="only by truncation"):
        preflight.warn_cannot_learn(dataclasses.replace(AGENT, gamma=1.0),
                                    TrainConfig(env="Pendulum-v1"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        preflight.warn_cannot_learn(AGENT, TrainConfig(total_steps=800))
        preflight.warn_cannot_learn(dataclasses.replace(AGENT, gamma=1.0),
                                    TrainConfig(env="CartPole-v1"))


def test_a_warning_is_one_line_on_the_command_line(run_cli, tmp_path):
    flags = list(FLAGS)
    flags[flags.index("--learning-starts") + 1] = "800"
    code, _, err = run_cli(["train", *flags, "--out", tmp_path / "run"])
    assert code == 0, err
    lines = err.strip().splitlines()
    assert lines == ["qlearn: warning: learning_starts=800 >= total_steps=800: the run ends "
                     "before its first gradient step"]


# ----- 6. NumPy integers -------------------------------------------------------------------
def test_numpy_integers_are_integers_in_every_field():
    agent_ints = {f.name: np.int64(getattr(AGENT, f.name)) for f in dataclasses.fields(AGENT)
                  if type(getattr(AGENT, f.name)) is int}
    train_ints = {k: np.int32(v) for k, v in TRAIN.items() if type(v) is int}
    train_ints["num_seeds"] = train_ints.pop("seeds")
    agent, train = make_configs(AGENT, **agent_ints, **train_ints,
                                hidden_sizes=(np.int64(8),))
    assert agent == AGENT and train.total_steps == 800 and agent.hidden_sizes == (8,)
    json.dumps(config_dict("dqn", agent, train))  # config.json can hold them
    spec = sweeps.parse_spec({"env": "CartPole-v1", "seeds": np.int64(2),
                              "space": {"batch_size": [np.int64(16)]}})
    assert spec.seeds == 2 and sweeps.options(spec, sweeps.expand(spec)[0])["batch_size"] == 16


# ----- 5. signals ----------------------------------------------------------------------------
def test_long_chunks_are_split_at_multiples_of_the_cap():
    config = TrainConfig(total_steps=1_000, eval_period=1_000, checkpoint_period=1_000)
    plans = skeleton.chunk_plans(config, 8, 0, max_chunk_steps=300)
    ends = [start + n * 8 for start, n, _ in plans]
    assert ends == [304, 600, 904, 1000]
    assert [evaluate for *_, evaluate in plans] == [False, False, False, True]
    # a run resumed at any boundary continues with the same chunks
    assert skeleton.chunk_plans(config, 8, 600, max_chunk_steps=300) == plans[2:]
    assert skeleton.MAX_CHUNK_STEPS <= 50_000


def test_split_chunks_change_no_result_and_resume_at_a_split_is_exact(tmp_path, monkeypatch):

    whole = qlearn.train(AGENT, out=tmp_path / "whole", tensorboard=False, **TRAIN)
    monkeypatch.setattr(skeleton, "MAX_CHUNK_STEPS", 96)  # ends 96, 192, 200, 288, 384, ...
    monkeypatch.setattr(skeleton, "CHUNK_SECONDS", 1e9)  # whatever this machine's pace
    split = qlearn.train(AGENT, out=tmp_path / "split", tensorboard=False, **TRAIN)
    _same_params(split.params, whole.params)
    real = jax_native.JaxNativeTrainer.run_chunk

    def run_chunk(self, state, hyperparams, plan):
        state, metrics = real(self, state, hyperparams, plan)
        if int(metrics["step"][0]) == 288:  # neither an evaluation nor a checkpoint
            os.kill(os.getpid(), signal.SIGINT)
        return state, metrics

    monkeypatch.setattr(jax_native.JaxNativeTrainer, "run_chunk", run_chunk)
    with pytest.raises(TrainingInterrupted) as stopped:
        qlearn.train(AGENT, out=tmp_path / "cut", tensorboard=False, **TRAIN)
    assert stopped.value.step == 288
    monkeypatch.setattr(jax_native.JaxNativeTrainer, "run_chunk", real)
    resumed = qlearn.resume(tmp_path / "cut", tensorboard=False)
    _same_params(resumed.params, whole.params)
    assert [r["eval_return_mean"] for r in resumed.metrics] == \
        [r["eval_return_mean"] for r in whole.metrics]


def _loaded(pid: int, library: str) -> bool:
    with open(f"/proc/{pid}/maps") as maps:
        return library in maps.read()


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs /proc")
def test_ctrl_c_while_the_command_starts_is_one_line_and_exit_130(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "qlearn.cli", "train", *FLAGS, "--out",
                             str(out)], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            text=True)
    deadline = time.monotonic() + 300
    while proc.poll() is None and not _loaded(proc.pid, "jaxlib") and \
            time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "the command ended before it loaded JAX"
    proc.send_signal(signal.SIGINT)  # while JAX loads (or, on a fast machine, later)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 130 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("qlearn: "), err
