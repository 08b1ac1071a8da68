"""Ctrl-C is never lost (issue #43): chunks sized from their measured time, a signal before
the first chunk abandons the start, the command's watchdog, tabular and gridworld runs that
a signal ends cleanly and that the same command starts again, and the run-folder lock
checked before anything is built."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

import qlearn
from qlearn.errors import RunFolderError, TrainingInterrupted
from qlearn.experiment import driver
from qlearn.loops import jax_native, select, skeleton

from test_robustness import AGENT, FLAGS, TRAIN, _same_params

pytestmark = pytest.mark.edge


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    return qlearn.train(AGENT, out=tmp_path_factory.mktemp("finished") / "run",
                        tensorboard=False, **TRAIN)


# ----- chunks sized from their time -----------------------------------------------------------
@pytest.mark.unit
def test_a_chunk_holds_the_iterations_that_fit_its_target_time():
    # 10 iterations of 4 env steps took 1 s: 0.1 s each, 5 fit in 0.5 s
    assert skeleton.chunk_limit(4, 10, 1.0, target=0.5) == 20
    assert skeleton.chunk_limit(4, 1, 100.0, target=0.5) == 4  # at least one iteration
    assert skeleton.chunk_limit(4, 1000, 1e-6, target=0.5) == skeleton.MAX_CHUNK_STEPS
    assert skeleton.next_chunk(qlearn.TrainConfig(total_steps=1000, eval_period=500,
                                                  checkpoint_period=1000), 8, 96, 20) == \
        (96, 1, False)  # ends at 104, the first iteration boundary past 100
    config = qlearn.TrainConfig(total_steps=1000, eval_period=500, checkpoint_period=1000)
    assert skeleton.next_chunk(config, 8, 0, 20_000, stop_at=100) == (0, 13, False)
    assert skeleton.next_chunk(config, 8, 200, 20_000, stop_at=100) == (200, 38, True)


@pytest.fixture
def calls(monkeypatch):
    """The plans of every chunk the JAX-native loop runs in the test."""
    plans = []
    real = jax_native.JaxNativeTrainer.run_chunk

    def counted(self, state, hyperparams, plan):
        plans.append(plan)
        return real(self, state, hyperparams, plan)

    monkeypatch.setattr(jax_native.JaxNativeTrainer, "run_chunk", counted)
    return plans


def test_a_paced_run_measures_its_pace_again_once_learning_starts(calls, monkeypatch):
    monkeypatch.setattr(skeleton, "CHUNK_SECONDS", 1e6)  # any pace fills a whole chunk
    qlearn.train(AGENT, out=None, **{**TRAIN, "total_steps": 200})
    # one iteration (4 env steps) to time, up to learning_starts (100), one iteration to
    # time the learning pace, then on to the evaluation at 200
    assert calls == [(0, 1, False), (4, 24, False), (100, 1, False), (104, 24, True)]


def test_chunks_of_one_iteration_compute_the_same_bits(finished, calls, tmp_path,
                                                        monkeypatch):
    monkeypatch.setattr(skeleton, "CHUNK_SECONDS", 0.0)  # every chunk one iteration
    short = qlearn.train(AGENT, out=tmp_path / "short", tensorboard=False, **TRAIN)
    assert len(calls) == TRAIN["total_steps"] // TRAIN["num_envs"]
    assert all(n == 1 for _, n, _ in calls)
    _same_params(short.params, finished.params)
    assert [r["eval_return_mean"] for r in short.metrics] == \
        [r["eval_return_mean"] for r in finished.metrics]


# ----- a signal before the first chunk ----------------------------------------------------------
def test_a_signal_while_the_run_starts_abandons_it_and_the_same_call_starts_again(
        finished, tmp_path, monkeypatch):
    real = jax_native.JaxNativeTrainer.init_state

    def interrupted(self, hyperparams):
        state = real(self, hyperparams)
        os.kill(os.getpid(), signal.SIGINT)  # handled before the first chunk
        return state

    monkeypatch.setattr(jax_native.JaxNativeTrainer, "init_state", interrupted)
    run = tmp_path / "run"
    with pytest.raises(TrainingInterrupted) as stopped:
        qlearn.train(AGENT, out=run, tensorboard=False, **TRAIN)
    assert (stopped.value.step, stopped.value.checkpoint) == (0, None)
    assert not driver.checkpoint_files(run) and not driver.ACTIVE
    monkeypatch.setattr(jax_native.JaxNativeTrainer, "init_state", real)
    again = qlearn.train(AGENT, out=run, tensorboard=False, **TRAIN)
    _same_params(again.params, finished.params)


def test_a_signal_before_a_resumed_runs_first_chunk_keeps_its_checkpoint(
        finished, tmp_path, monkeypatch):
    run = tmp_path / "run"

    def stop_at_400(rows):
        if rows[0]["step"] >= 400:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(TrainingInterrupted):
        qlearn.train(AGENT, out=run, tensorboard=False, on_chunk=stop_at_400, **TRAIN)
    [kept] = driver.checkpoint_files(run)
    before = kept.read_bytes()
    real = jax_native.JaxNativeTrainer.run_chunk

    def interrupted(self, state, hyperparams, plan):
        os.kill(os.getpid(), signal.SIGINT)
        return real(self, state, hyperparams, plan)

    monkeypatch.setattr(jax_native.JaxNativeTrainer, "run_chunk", interrupted)
    with pytest.raises(TrainingInterrupted) as stopped:
        qlearn.resume(run, tensorboard=False)
    assert stopped.value.checkpoint == kept and kept.read_bytes() == before
    monkeypatch.setattr(jax_native.JaxNativeTrainer, "run_chunk", real)
    _same_params(qlearn.resume(run, tensorboard=False).params, finished.params)


# ----- the command's watchdog -------------------------------------------------------------------
_STUBBORN = textwrap.dedent("""
    import sys, time, types
    from qlearn.cli import catalog, console

    def stubborn(args):  # swallows every KeyboardInterrupt, as a callback of JAX's can
        print("ready", flush=True)
        while True:
            try:
                time.sleep(0.01)
            except KeyboardInterrupt:
                pass

    catalog.HANDLERS["algos"] = stubborn
    if "half-imported" in sys.argv:  # the signal lands while the driver module imports
        sys.modules["qlearn.experiment.driver"] = types.ModuleType("qlearn.experiment.driver")
    sys.argv = ["qlearn", "algos"]
    console()
""")


@pytest.mark.parametrize("signum, driver_module", [(signal.SIGINT, "not imported"),
                                                   (signal.SIGTERM, "not imported"),
                                                   (signal.SIGINT, "half-imported")])
def test_the_watchdog_ends_a_command_that_swallowed_the_signal(signum, driver_module):
    proc = subprocess.Popen([sys.executable, "-c", _STUBBORN, driver_module],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signum, err
    assert err.strip().splitlines() == ["qlearn: interrupted"]


# ----- signals at any moment of a command ---------------------------------------------------
def _loaded(pid: int, library: str) -> bool:
    try:
        with open(f"/proc/{pid}/maps") as maps:
            return library in maps.read()
    except OSError:
        return False


def _interrupt(argv, delay: float, env=None):
    """Run ``qlearn argv`` in a fresh process, SIGINT it ``delay`` s after JAX loaded;
    (exit status, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "qlearn", *map(str, argv)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})
    deadline = time.monotonic() + 300
    while proc.poll() is None and not _loaded(proc.pid, "jaxlib") and \
            time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(delay)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=600)
    return proc.returncode, err


def _clean_end(code: int, err: str) -> None:
    """Finished, or interrupted with one last line; never killed by a signal (-11)."""
    assert code in (0, 130), (code, err)
    assert "Traceback" not in err and "Exception ignored" not in err, err
    if code == 130:
        assert err.strip().splitlines()[-1].startswith("qlearn: "), err


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs /proc")
@pytest.mark.parametrize("delay", [0.5, 2.0])
def test_ctrl_c_during_a_cold_start_or_a_chunk_then_the_run_continues(tmp_path, delay):
    out = tmp_path / "run"
    cold = {"QLEARN_CACHE_DIR": str(tmp_path / "cache")}  # compiling, most likely
    code, err = _interrupt(["train", *FLAGS, "--out", out], delay, cold)
    _clean_end(code, err)
    again = ["train", "--resume", out] if driver.checkpoint_files(out) else \
        ["train", *FLAGS, "--out", out]  # nothing saved: the same command starts again
    if code == 130:
        done = subprocess.run([sys.executable, "-m", "qlearn", *map(str, again)],
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr
    assert (out / "checkpoints" / "final.msgpack").exists()


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs /proc")
@pytest.mark.parametrize("argv", [
    ["tabular", "--env", "GridWorld-10x10", "--total-steps", "200000"],
    ["gridworld", "--episodes", "300"]], ids=["tabular", "gridworld"])
def test_ctrl_c_ends_tabular_commands_cleanly_and_the_same_command_runs_again(tmp_path,
                                                                             argv):
    for attempt, delay in enumerate((0.2, 1.0, 2.0)):
        out = tmp_path / f"run{attempt}"
        code, err = _interrupt([*argv, "--out", out], delay)
        _clean_end(code, err)
        if code == 130:
            done = subprocess.run([sys.executable, "-m", "qlearn", *argv, "--out", str(out)],
                                  capture_output=True, text=True, timeout=600)
            assert done.returncode == 0, done.stderr
        assert (out / "result.json").exists()


def test_an_interrupted_tabular_folder_takes_the_same_command_only(tmp_path, run_cli,
                                                                  monkeypatch):
    from qlearn.experiment import plots

    out = tmp_path / "run"
    argv = ["tabular", "--episodes", "20", "--out", out]

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(plots, "learning_curves", interrupted)
        code, _, err = run_cli(argv)
    assert code == 130 and err.strip().splitlines()[-1] == "qlearn: interrupted"
    assert (out / "config.json").exists() and not (out / "result.json").exists()
    code, _, err = run_cli(["tabular", "--episodes", "30", "--out", out])
    assert code == 2 and "already holds a run" in err
    code, _, err = run_cli(argv)
    assert code == 0 and (out / "result.json").exists(), err
    code, _, err = run_cli(argv)
    assert code == 2 and "already holds a run" in err


# ----- the lock before anything is built ----------------------------------------------------
def test_a_folder_in_use_is_refused_before_the_run_is_built(finished, tmp_path, monkeypatch):
    run = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\n"
         "from qlearn.experiment.run_folder import hold\n"
         f"with hold({str(run)!r}):\n    print('held', flush=True)\n    time.sleep(600)\n"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        built = []
        monkeypatch.setattr(select, "make_trainer", lambda *a, **k: built.append(1))
        with pytest.raises(RunFolderError, match="in use by another qlearn process"):
            qlearn.train(AGENT, out=run, tensorboard=False, **TRAIN)
        (run / "config.json").write_bytes((finished.run_dir / "config.json").read_bytes())
        with pytest.raises(RunFolderError, match="in use by another qlearn process"):
            qlearn.resume(run)
        assert built == []
    finally:
        holder.kill()
        holder.wait()
