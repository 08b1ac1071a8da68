"""The qlearn command: bad input is one line and exit 2 with no run folder; a short run
writes a complete run folder that evaluate and plot read back. In-process (the run_cli
fixture of conftest.py), plus one subprocess run of the installed console script."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from qlearn.cli.flags import field_docs

pytestmark = pytest.mark.edge


BAD_INPUT = [
    (["--env", "NoSuchEnv-v0"], "--env='NoSuchEnv-v0': unknown environment"),
    (["--env", "Pendulum-v1"], "--env='Pendulum-v1': has a continuous action space"),
    (["--learning-rate", "0"], "--learning-rate=0.0: must be a finite number > 0"),
    (["--learning-rate", "-1e-3"], "--learning-rate=-0.001: must be a finite number > 0"),
    (["--learning-rate", "inf"], "--learning-rate=inf: must be a finite number > 0"),
    (["--batch-size", "0"], "--batch-size=0: must be an integer >= 1"),
    (["--total-steps", "-5"], "--total-steps=-5: must be an integer >= 1"),
    (["--total-steps", "0"], "--total-steps=0: must be an integer >= 1"),
    (["--buffer-size", "32", "--batch-size", "64"], "--buffer-size=32: must be >= batch_size"),
    (["--gamma", "1.01"], "--gamma=1.01: must be in [0, 1]"),
    (["--gamma", "-0.1"], "--gamma=-0.1: must be in [0, 1]"),
    (["--epsilon-start", "2"], "--epsilon-start=2.0: must be in [0, 1]"),
    (["--epsilon-end", "-0.5"], "--epsilon-end=-0.5: must be in [0, 1]"),
    (["--learning-rate", "abc"], "argument --learning-rate: invalid float value: 'abc'"),
    (["--seeds", "0"], "--seeds=0: must be an integer >= 1"),
    (["--n-step", "0"], "--n-step=0: must be an integer >= 1"),
    (["--multi-step-correction", "retrace2"],
     "--multi-step-correction='retrace2': allowed: none, importance_sampling, tree_backup"),
    (["--td-lambda", "1.5"], "--td-lambda=1.5: must be in [0, 1]"),
    (["--optimizer", "sgd"], "--optimizer='sgd': allowed: adam, radam, rmsprop"),
    (["--max-importance-ratio", "0"], "--max-importance-ratio=0.0: must be > 0"),
    (["--n-step", "10", "--buffer-size", "150"],
     "--buffer-size=150: must be >= num_envs * n_step (16 * 10)"),
]


@pytest.mark.parametrize("args,message", BAD_INPUT, ids=[" ".join(a) for a, _ in BAD_INPUT])
def test_bad_input_is_one_line_exit_2_and_no_run_folder(tmp_path, run_cli, args, message):
    out = tmp_path / "run"
    code, _, err = run_cli(["train", *args, "--out", out])
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("qlearn") and message in lines[0]  # the message names the flag
    assert "Traceback" not in err
    assert not out.exists()


def test_console_script_bad_input_is_one_line_exit_2_without_traceback(tmp_path):
    script = Path(sys.executable).with_name("qlearn")
    if not script.exists():
        pytest.skip("the qlearn console script is not installed beside this Python")
    out = tmp_path / "run"
    proc = subprocess.run([str(script), "train", "--learning-rate", "-1e-3", "--out", str(out)],
                          capture_output=True, text=True, env=dict(os.environ), timeout=600)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "qlearn: error: --learning-rate=-0.001: must be a finite number > 0"]
    assert "Traceback" not in proc.stderr and not out.exists()


def test_evaluate_of_a_missing_run_is_one_line(tmp_path, run_cli):
    code, _, err = run_cli(["evaluate", tmp_path / "nothing"])
    assert code == 2
    assert err.strip().splitlines() == [
        f"qlearn: error: {tmp_path / 'nothing'}: not a run folder (no config.json)"]


def test_field_docs_reads_the_attributes_section():
    class Example:
        """Summary.

        Attributes:
          alpha: the first
            and its continuation.
          beta, gamma: shared by two fields (50% each).

        Returns nothing.
        """

    assert field_docs(Example) == {"alpha": "the first and its continuation.",
                                   "beta": "shared by two fields (50% each).",
                                   "gamma": "shared by two fields (50% each)."}


def test_flag_help_is_the_field_description_and_its_default(run_cli):
    from qlearn.agents.dqn import DQNConfig
    from qlearn.loops.train_config import TrainConfig

    code, stdout, _ = run_cli(["train", "--help"])
    assert code == 0
    text = " ".join(stdout.split())  # argparse wraps lines
    exploration = field_docs(DQNConfig)["exploration"]
    assert exploration.startswith('"epsilon_greedy" (greedy w.p. 1-eps')
    assert f"--exploration STR {exploration} (default: epsilon_greedy)" in text
    assert f"--seeds INT {field_docs(TrainConfig)['num_seeds']} (default: 1)" in text
    plain = field_docs(TrainConfig)["loop"].replace("``", "")
    assert "``" in field_docs(TrainConfig)["loop"] and f"--loop STR {plain}" in text
    for argv in (["train", "--algo", "pqn"], ["train", "--algo", "qt_opt"], ["compare"],
                 ["tabular"], ["sweep"]):
        code, stdout, _ = run_cli([*argv, "--help"])
        assert code == 0 and "``" not in stdout, argv  # plain text, no reST markup


def test_short_run_writes_a_complete_run_folder(tmp_path, run_cli):
    out = tmp_path / "run"
    code, _, err = run_cli(["train", "--total-steps", "2000", "--eval-period", "1000",
                            "--seeds", "2", "--num-envs", "4", "--learning-starts", "500",
                            "--hidden-sizes", "16,16", "--double-q", "--no-progress",
                            "--out", out])
    assert code == 0, err
    config = json.loads((out / "config.json").read_text())
    assert config["agent"]["double_q"] is True
    assert config["agent"]["hidden_sizes"] == [16, 16]
    assert config["train"]["num_seeds"] == 2
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    # iterations are 4 envs x (16 // 4) steps = 16 env steps: the eval due at 1000 fires at
    # the first iteration boundary past it, 1008; the last at total_steps
    assert [(r["seed"], r["step"]) for r in rows] == [("0", "1008"), ("1", "1008"),
                                                       ("0", "2000"), ("1", "2000")]
    for column in ("eval_return_mean", "eval_return_std", "avg_max_q", "loss", "epsilon",
                   "wall_s"):
        assert rows[-1][column] not in ("", "nan"), column
    assert float(rows[-1]["wall_s"]) >= float(rows[0]["wall_s"]) > 0
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert (out / "checkpoints" / "final.msgpack").exists()
    assert len(list((out / "tb").glob("seed_*/events.out.tfevents.*"))) == 2

    code, stdout, err = run_cli(["evaluate", out, "--episodes", "3"])
    assert code == 0, err
    assert "seed 0: mean" in stdout and "seed 1: mean" in stdout
    code, _, err = run_cli(["evaluate", out, "--episodes", "3", "--params", "best"])
    assert code == 0, err
    assert (out / "checkpoints" / "best.msgpack").exists()

    figure = tmp_path / "both.png"
    code, _, err = run_cli(["plot", out, out, "--out", figure])
    assert code == 0, err
    assert figure.stat().st_size > 1000
    code, stdout, err = run_cli(["plot", out])  # default: into the first run's folder
    assert code == 0 and stdout.strip() == f"wrote {out / 'learning_curves.png'}", err
    from qlearn.cli import commands
    assert commands._plot_title([out, out]) == "DQN on CartPole-v1"

    code, _, err = run_cli(["train", "--out", out])
    assert code == 2
    assert "already holds a run" in err


def test_corrupt_checkpoint_is_a_clear_error(tmp_path, run_cli):
    out = tmp_path / "run"
    code, _, err = run_cli(["train", "--total-steps", "1000", "--eval-period", "1000",
                            "--no-progress", "--num-envs", "4", "--hidden-sizes", "8",
                            "--out", out])
    assert code == 0, err
    (out / "checkpoints" / "final.msgpack").write_bytes(b"not a checkpoint")
    code, _, err = run_cli(["evaluate", out, "--episodes", "1"])  # falls back to best
    assert code == 0 and len(err.strip().splitlines()) == 1
    assert "not a qlearn checkpoint" in err and "using the best parameters" in err
    (out / "checkpoints" / "best.msgpack").write_bytes(b"not a checkpoint either")
    code, _, err = run_cli(["evaluate", out])
    assert code == 2
    assert "best.msgpack: not a qlearn checkpoint" in err
    assert len(err.strip().splitlines()) == 1
