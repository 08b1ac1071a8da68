"""Runs that nothing can break (issue #20): one writer per run folder, a run that stopped
before its first checkpoint, corrupt or foreign files, and user mistakes as one line.

Bounds, memory, warnings and signals: tests/test_robustness_limits.py.
"""

import dataclasses
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

import qlearn
from qlearn.errors import ConfigError, QlearnWarning, RunFolderError, TrainingDiverged
from qlearn.experiment import checkpoint, driver
from qlearn.experiment.run_folder import hold, read_metrics, write_atomic

pytestmark = pytest.mark.edge

# A tiny CartPole run: iterations of 4 env steps, evaluations every 200 steps, full
# checkpoints at 400 and 800 (the end).
AGENT = qlearn.DQNConfig(hidden_sizes=(8,), batch_size=16, buffer_size=400,
                         learning_starts=100, train_period=4, target_update_period=100,
                         epsilon_decay_steps=200)
TRAIN = dict(env="CartPole-v1", seeds=1, total_steps=800, eval_period=200,
             checkpoint_period=400, num_envs=4, num_eval_episodes=2, num_heldout_states=8)
FLAGS = ["--env", "CartPole-v1", "--hidden-sizes", "8", "--batch-size", "16",
         "--buffer-size", "400", "--learning-starts", "100", "--train-period", "4",
         "--target-update-period", "100", "--epsilon-decay-steps", "200",
         "--total-steps", "800", "--eval-period", "200", "--checkpoint-period", "400",
         "--num-envs", "4", "--num-eval-episodes", "2", "--num-heldout-states", "8",
         "--no-progress"]


def _same_params(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _one_error_line(err: str, code: int, expected: int = 2) -> str:
    lines = err.strip().splitlines()
    assert code == expected and len(lines) == 1 and "Traceback" not in err, (code, err)
    assert lines[0].startswith("qlearn: error: ")
    return lines[0]


def _flip_a_byte(path):
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    return qlearn.train(AGENT, out=tmp_path_factory.mktemp("finished") / "run",
                        tensorboard=False, **TRAIN)


@pytest.fixture
def copy_of(tmp_path, finished):
    def copy(name="run"):
        target = tmp_path / name
        shutil.copytree(finished.run_dir, target)
        return target

    return copy


# ----- 1. one writer per run folder ---------------------------------------------------------
def _holder(folder):
    """A process holding ``folder``'s lock until killed."""
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\n"
         "from qlearn.experiment.run_folder import hold\n"
         "with hold(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(600)\n",
         str(folder)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_held_run_folder_refuses_every_other_writer(copy_of, tmp_path, run_cli):
    run = copy_of()
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir()}
    proc = _holder(run)
    try:
        in_use = f"in use by another qlearn process (pid {proc.pid})"
        with pytest.raises(RunFolderError, match=rf"pid {proc.pid}"):
            qlearn.train(AGENT, out=run, tensorboard=False, **TRAIN)
        with pytest.raises(RunFolderError, match=rf"pid {proc.pid}"):
            qlearn.resume(run)
        code, _, err = run_cli(["train", "--resume", run, "--no-progress"])
        assert in_use in _one_error_line(err, code)
        sweep_dir = tmp_path / "sweep"
        sweep_holder = _holder(sweep_dir)
        try:
            with pytest.raises(RunFolderError, match=rf"pid {sweep_holder.pid}"):
                qlearn.sweep({"env": "CartPole-v1", "space": {"learning_rate": [0.01]}},
                             sweep_dir)
        finally:
            sweep_holder.kill()
            sweep_holder.wait()
    finally:
        proc.kill()
        proc.wait()
    assert {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir()} == before
    with hold(run), hold(run):  # released when its holder died; nests in one process
        pass


def test_the_api_refuses_a_folder_that_holds_a_run(copy_of):
    run = copy_of()
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir()}
    with pytest.raises(RunFolderError, match="already holds a run"):
        qlearn.train(AGENT, out=run, tensorboard=False, **TRAIN)
    assert {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir()} == before


def test_pruning_keeps_the_newest_checkpoints_by_step_not_by_name(tmp_path):
    # by name, "step_1000000000000" sorts before "step_999999999999"
    for step in (999_999_999_999, 10**12):
        driver.write_run_checkpoint(tmp_path, step, b"x", keep=1)
    assert [p.name for p in driver.checkpoint_files(tmp_path)] == ["step_1000000000000.ckpt"]


@pytest.mark.slow
def test_two_trainings_started_together_into_one_folder(tmp_path):
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "qlearn.cli", "train", *FLAGS, "--out", str(out)]
    procs = [subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                              text=True) for _ in range(2)]
    results = [(proc.wait(timeout=600), proc.stderr.read()) for proc in procs]
    assert sorted(code for code, _ in results) == [0, 2], results
    refused = next(err for code, err in results if code == 2)
    assert "in use by another qlearn process (pid" in refused or "already holds a run" in \
        refused, refused
    steps = [row["step"] for row in read_metrics(out)]
    assert steps == sorted(steps) and len(steps) == len(set(steps)) == 4


# ----- 2. a run that stopped before its first checkpoint ------------------------------------
class _Died(Exception):
    pass


def test_a_run_that_stopped_before_its_first_checkpoint_resumes_from_the_start(
        tmp_path, finished, run_cli):
    run = tmp_path / "run"

    def die(rows):
        raise _Died

    with pytest.raises(_Died):
        qlearn.train(AGENT, out=run, tensorboard=False, on_chunk=die, **TRAIN)
    assert (run / "config.json").exists() and not driver.checkpoint_files(run)
    # another command is refused; the same one starts the run again, as resume does
    code, _, err = run_cli(["train", *FLAGS, "--seed", "7", "--out", run])
    assert "already holds a run" in _one_error_line(err, code)
    with pytest.raises(_Died):
        qlearn.train(AGENT, out=run, tensorboard=False, on_chunk=die, **TRAIN)
    again = qlearn.train(AGENT, out=run, tensorboard=False, **TRAIN)
    _same_params(again.params, finished.params)
    assert [r["step"] for r in read_metrics(run)] == [r["step"] for r in finished.metrics]
    with pytest.raises(_Died):
        qlearn.train(AGENT, out=tmp_path / "second", tensorboard=False, on_chunk=die, **TRAIN)
    resumed = qlearn.resume(tmp_path / "second", tensorboard=False)
    _same_params(resumed.params, finished.params)
    assert [r["eval_return_mean"] for r in resumed.metrics] == \
        [r["eval_return_mean"] for r in finished.metrics]


def test_a_folder_whose_first_write_failed_is_accepted_again(tmp_path, finished):
    """A run whose first write hit a full disk (config.json written, metrics.csv not)
    leaves a folder the same command accepts again; another run's folder is refused."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text('{"format_version": 1, "algo": "dq')  # cut short
    again = qlearn.train(AGENT, out=run, tensorboard=False, **TRAIN)
    _same_params(again.params, finished.params)
    with pytest.raises(RunFolderError, match="already holds a run"):
        qlearn.train(AGENT, out=run, tensorboard=False, **TRAIN)


# ----- 3. user-caused OS errors are one line ------------------------------------------------
@pytest.fixture
def odd_paths(tmp_path, finished):
    """Named paths a user may get wrong."""
    file = tmp_path / "file"
    file.write_text("not a folder")
    paths = {"FILE": file, "LONG": tmp_path / ("a" * 300)}
    for name, content in (("LIST", b"[1, 2]"), ("BYTES", bytes(range(256)) * 4)):
        paths[name] = tmp_path / name.lower()
        paths[name].mkdir()
        (paths[name] / "config.json").write_bytes(content)
    paths["DIRCONFIG"] = tmp_path / "dirconfig"
    (paths["DIRCONFIG"] / "config.json").mkdir(parents=True)
    paths["CKPTDIR"] = tmp_path / "ckptdir"
    (paths["CKPTDIR"] / "checkpoints" / "step_000000000400.ckpt").mkdir(parents=True)
    shutil.copy(finished.run_dir / "config.json", paths["CKPTDIR"])
    paths["NOROWS"] = tmp_path / "norows"
    paths["NOROWS"].mkdir()
    (paths["NOROWS"] / "metrics.csv").write_text("seed,step,eval_return_mean\n")
    return paths


@pytest.mark.parametrize("argv, created", [
    (["train", "--out", "FILE/x", "--total-steps", "800"], "FILE/x"),
    (["train", "--out", "LONG", "--total-steps", "800"], None),
    (["collect", "--env", "CartPole-v1", "--steps", "8", "--out", "FILE/x.npz"], "FILE/x.npz"),
    (["tabular", "--env", "FrozenLake-v1", "--out", "FILE/x"], "FILE/x"),
    (["gridworld", "--out", "FILE/x"], "FILE/x"),
    (["evaluate", "FILE"], None),
    (["plot", "NOROWS", "--out", "x.foo"], "x.foo"),
    (["plot", "NOROWS"], None),
    (["evaluate", "LIST"], None),
    (["evaluate", "BYTES"], None),
    (["evaluate", "DIRCONFIG"], None),
    (["train", "--resume", "CKPTDIR", "--no-progress"], None),
], ids=["train-out-under-a-file", "name-too-long", "collect-out-under-a-file",
        "tabular-out-under-a-file", "gridworld-out-under-a-file", "evaluate-a-file",
        "plot-unknown-file-type", "plot-no-rows", "config-a-list", "config-random-bytes",
        "config-a-folder", "checkpoint-a-folder"])
def test_user_caused_os_errors_are_one_line(run_cli, odd_paths, tmp_path, monkeypatch,
                                            argv, created):
    monkeypatch.chdir(tmp_path)

    def real(arg):
        name, _, rest = arg.partition("/")
        return str(odd_paths[name] / rest if rest else odd_paths[name]) \
            if name in odd_paths else arg

    code, _, err = run_cli([real(arg) for arg in argv])
    _one_error_line(err, code)
    if created is not None:
        assert not os.path.lexists(real(created))


def _failing_open(monkeypatch, suffix: str, errno_: int):
    """Make every write of a file whose name ends with ``suffix`` fail with ``errno_``."""
    import builtins

    from qlearn.experiment import run_folder

    def fake_open(path, mode="r", *args, **kwargs):
        f = builtins.open(path, mode, *args, **kwargs)
        if str(path).endswith(suffix) and "w" in mode:
            def write(data):
                raise OSError(errno_, os.strerror(errno_))
            f.write = write
        return f

    monkeypatch.setattr(run_folder, "open", fake_open, raising=False)


def test_a_full_disk_while_training_is_one_line_exit_1_with_no_temporary_file(
        tmp_path, run_cli, monkeypatch):
    import errno

    out = tmp_path / "run"
    _failing_open(monkeypatch, "step_000000000800.ckpt.tmp", errno.ENOSPC)
    code, _, err = run_cli(["train", *FLAGS, "--out", out])
    line = _one_error_line(err, code, expected=1)
    assert "step_000000000800.ckpt: No space left on device" in line
    assert "step_000000000400.ckpt" in line  # the checkpoint kept, named
    assert not list(out.rglob("*.tmp"))
    checkpoint.verify(out / "checkpoints" / "step_000000000400.ckpt")


def test_a_read_only_folder_before_training_is_one_line_and_leaves_nothing(
        tmp_path, run_cli, monkeypatch):
    import errno

    out = tmp_path / "run"
    _failing_open(monkeypatch, "config.json.tmp", errno.EROFS)
    code, _, err = run_cli(["train", *FLAGS, "--out", out])
    assert "config.json: Read-only file system" in _one_error_line(err, code)
    assert not list(out.rglob("*.tmp"))


def test_a_failed_write_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    import errno

    path = tmp_path / "file.json"
    write_atomic(path, b"old")
    _failing_open(monkeypatch, "file.json.tmp", errno.ENOSPC)
    with pytest.raises(OSError) as failed:
        write_atomic(path, b"new")
    assert failed.value.filename == str(path) and path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["file.json"]


# ----- 6. the smaller ones -----------------------------------------------------------------
def test_resuming_a_diverged_run_names_the_checkpoint_it_resumed_from(tmp_path):
    import math

    out = tmp_path / "run"
    config = qlearn.DQNConfig(hidden_sizes=(8,), learning_rate=1e30, max_grad_norm=math.inf,
                              learning_starts=600, buffer_size=500, batch_size=16,
                              train_period=4)
    options = dict(env="Probe-TimeLimit", total_steps=20_000, eval_period=1_000,
                   checkpoint_period=500, num_envs=4, tensorboard=False)
    with pytest.raises(TrainingDiverged) as first:
        qlearn.train(config, out=out, **options)
    with pytest.raises(TrainingDiverged) as again:
        qlearn.resume(out, tensorboard=False)
    assert again.value.checkpoint == first.value.checkpoint
    assert f"the last good checkpoint is {first.value.checkpoint}" in str(again.value)


def test_evaluate_refuses_parameters_copied_from_another_run(copy_of, tmp_path):
    run = copy_of()
    other = qlearn.train(dataclasses.replace(AGENT, learning_rate=3e-3),
                         out=tmp_path / "other", tensorboard=False, **TRAIN)
    shutil.copy(other.run_dir / "checkpoints" / "final.msgpack", run / "checkpoints")
    with pytest.raises(RunFolderError, match="written by another run"):
        qlearn.evaluate(run, episodes=1)


def test_a_sweep_rerun_runs_a_finished_trial_again_when_its_files_are_corrupt(tmp_path):
    base = {"hidden_sizes": [8], "batch_size": 16, "buffer_size": 400, "learning_starts": 100,
            "train_period": 4, "target_update_period": 100, "epsilon_decay_steps": 200,
            **{k: v for k, v in TRAIN.items() if k not in ("env", "seeds")}}
    spec = {"env": "CartPole-v1", "seeds": 1, "base": base,
            "space": {"learning_rate": [1e-3]}}
    first = qlearn.sweep(spec, tmp_path / "sweep", tensorboard=False)
    (trial,) = (tmp_path / "sweep" / "runs").iterdir()
    _flip_a_byte(trial / "checkpoints" / "final.msgpack")
    with pytest.warns(QlearnWarning, match="corrupt"):
        again = qlearn.sweep(spec, tmp_path / "sweep", tensorboard=False)
    assert again.starts == {label: [800] for label in first.runs}
    checkpoint.verify(trial / "checkpoints" / "final.msgpack")
    assert not again.failed and again.runs.keys() == first.runs.keys()


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous(copy_of, finished):
    run = copy_of()
    _flip_a_byte(run / "checkpoints" / "step_000000000800.ckpt")
    with pytest.warns(QlearnWarning, match="falling back to the previous checkpoint"):
        resumed = qlearn.resume(run, tensorboard=False)
    _same_params(resumed.params, finished.params)


@pytest.mark.parametrize("argv", [["--hidden-sizes", "128,,128"], ["--hidden-sizes", "128,"],
                                  ["--out", ""], ["--out", " "]])
def test_empty_layer_sizes_and_an_empty_out_are_refused(run_cli, argv):
    code, _, err = run_cli(["train", *argv])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "invalid" in err


def test_the_api_refuses_an_empty_out_and_loading_a_file(tmp_path):
    with pytest.raises(ConfigError, match="must be a path"):
        qlearn.train(AGENT, out="", tensorboard=False, **TRAIN)
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunFolderError, match="is a file, not a run folder"):
        qlearn.load(tmp_path / "file")


def test_train_takes_an_algorithm_name_and_refuses_other_objects():
    with pytest.raises(ConfigError) as by_name:  # "dqn" accepted, then validated
        qlearn.train("dqn", total_steps=0)
    assert by_name.value.field == "total_steps"
    with pytest.raises(ConfigError) as unknown:
        qlearn.train("dqm")
    assert unknown.value.field == "algo"
    with pytest.raises(ConfigError) as other:
        qlearn.train(3)
    assert other.value.field == "config"
