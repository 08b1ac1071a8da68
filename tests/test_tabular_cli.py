"""``qlearn tabular`` and ``qlearn gridworld``: bad input is one line and exit 2 with no
run folder; runs write complete folders. In-process (the run_cli fixture of conftest.py)
to stay fast, plus one subprocess run of the installed entry point."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from qlearn.envs import registry

pytestmark = pytest.mark.edge


BAD_TABULAR = [
    (["--env", "CartPole-v1"], "--env='CartPole-v1': not a tabular environment; allowed: "
                               "GridWorld-5x5"),
    (["--algo", "dqn"], "--algo='dqn': allowed: q_learning, sarsa, expected_sarsa, "
                        "policy_iteration, value_iteration"),
    (["--gamma", "1.5"], "--gamma=1.5: must be in [0, 1]"),
    (["--gamma", "-0.1"], "--gamma=-0.1: must be in [0, 1]"),
    (["--episodes", "10", "--total-steps", "100"],
     "--episodes=10: give either --episodes or --total-steps, not both"),
    (["--episodes", "0"], "--episodes=0: must be an integer >= 1"),
    (["--total-steps", "-5"], "--total-steps=-5: must be an integer >= 1"),
    (["--seeds", "0"], "--seeds=0: must be an integer >= 1"),
    (["--learning-rate", "0"], "--learning-rate=0.0: must be in (0, 1]"),
    (["--epsilon-start", "2"], "--epsilon-start=2.0: must be in [0, 1]"),
    (["--exploration", "greedy"], "--exploration='greedy': allowed: epsilon_greedy"),
    # ez_greedy carries an option between steps; tabular TD's policies are memoryless
    (["--exploration", "ez_greedy"],
     "--exploration='ez_greedy': allowed: epsilon_greedy, epsilon_greedy_mixture, boltzmann"),
    (["--step-size", "adam"], "--step-size='adam': allowed: constant, inverse_count"),
    (["--episodes", "7", "--num-evals", "3"],
     "--num-evals=3: must be an integer >= 1 that divides the budget (7 episodes)"),
    (["--gamma", "abc"], "argument --gamma: invalid float value: 'abc'"),
    (["--evaluation", "guess"], "--evaluation='guess': allowed: exact, iterative"),
]


@pytest.mark.parametrize("args,message", BAD_TABULAR, ids=[" ".join(a) for a, _ in BAD_TABULAR])
def test_tabular_bad_input_is_one_line_exit_2_and_no_run_folder(tmp_path, run_cli, args, message):
    out = tmp_path / "run"
    code, _, err = run_cli(["tabular", *args, "--out", str(out)])
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("qlearn") and message in lines[0]
    assert "Traceback" not in err
    assert not out.exists()


def test_gridworld_gamma_one_from_always_right_is_one_line(tmp_path, run_cli):
    out = tmp_path / "grid"
    code, _, err = run_cli(["gridworld", "--gamma", "1", "--out", str(out)])
    assert code == 2
    assert err.strip().splitlines() == [
        "qlearn: error: --gamma=1.0: the policy never ends the episode from 20 of 25 states "
        "(e.g. state 0 (row 0, col 0)), so its value under gamma = 1 does not converge; use "
        "gamma < 1 or a policy that reaches a terminal state"]
    assert not out.exists()


def test_tabular_error_lists_gymnasium_ids_among_the_allowed(run_cli, tmp_path):
    code, _, err = run_cli(["tabular", "--env", "FrozenLake-v2", "--out", tmp_path / "run"])
    assert code == 2
    allowed = err.strip().split("allowed: ")[1].split(", ")
    assert {"FrozenLake-4x4", "FrozenLake-v1", "FrozenLake8x8-v1", "CliffWalking-v1"} <= set(
        allowed)


@pytest.mark.parametrize("gym_id,own_id", [("FrozenLake-v1", "FrozenLake-4x4"),
                                           ("FrozenLake8x8-v1", "FrozenLake-8x8"),
                                           ("CliffWalking-v1", "CliffWalking")])
def test_gymnasium_ids_name_the_same_models(gym_id, own_id):
    import gymnasium as gym

    assert gym_id in registry.tabular_ids(coords=False)
    mdp, own = registry.make_mdp(gym_id), registry.make_mdp(own_id)
    np.testing.assert_array_equal(mdp.transition, own.transition)
    np.testing.assert_array_equal(mdp.expected_reward, own.expected_reward)
    if gym_id.startswith("FrozenLake"):
        # Gymnasium's default map and is_slippery=True (its default): 1/3 each way
        default = gym.make(gym_id).unwrapped
        assert default.nrow == mdp.grid_shape[0] and default.ncol == mdp.grid_shape[1]
        assert mdp.grid_shape == ((4, 4) if gym_id == "FrozenLake-v1" else (8, 8))
        np.testing.assert_allclose(mdp.transition[0, 0].max(), 2 / 3)  # left in the corner


def test_tabular_runs_on_a_gymnasium_id(tmp_path, run_cli):
    out = tmp_path / "run"
    code, stdout, err = run_cli(["tabular", "--env", "FrozenLake8x8-v1", "--total-steps", "2000",
                                 "--no-progress", "--out", out])
    assert code == 0, err
    config = json.loads((out / "config.json").read_text())
    assert config["env"] == "FrozenLake8x8-v1" and config["run"]["total_steps"] == 2000
    assert np.load(out / "q_table.npy").shape == (1, 64, 4)
    assert "greedy return within the time limit" in stdout


def test_tabular_refuses_an_existing_run_folder(tmp_path, run_cli):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text("{}")
    code, _, err = run_cli(["tabular", "--episodes", "10", "--out", str(out)])
    assert code == 2 and "already holds a run" in err


def test_tabular_td_run_writes_a_complete_folder(tmp_path, run_cli):
    out = tmp_path / "run"
    code, stdout, _ = run_cli(["tabular", "--env", "GridWorld-5x5", "--algo", "sarsa",
                               "--seeds", "3", "--episodes", "40", "--gamma", "0.9",
                               "--epsilon-start", "0.5", "--epsilon-end", "0.5",
                               "--out", str(out), "--no-progress"])
    assert code == 0
    for name in ("config.json", "metrics.csv", "q_table.npy", "episode_returns.npy",
                 "learning_curve.png", "policy.png", "policy.txt"):
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["algo"] == "sarsa" and config["env"] == "GridWorld-5x5"
    assert config["tabular"]["gamma"] == 0.9 and config["run"]["num_seeds"] == 3
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == 3 * 20  # 20 evaluations (the largest divisor of 40 up to 20) x 3 seeds
    assert {"seed", "step", "episodes", "eval_return_mean", "max_abs_q_error"} <= set(rows[0])
    assert np.load(out / "q_table.npy").shape == (3, 25, 4)
    assert np.load(out / "episode_returns.npy").shape == (3, 40)
    assert "greedy return within the time limit" in stdout and "max |Q - Q*|" in stdout
    # the learning-curve columns are readable by `qlearn plot`
    code, stdout, _ = run_cli(["plot", str(out), "--out", str(tmp_path / "c.png")])
    assert code == 0 and (tmp_path / "c.png").is_file()


@pytest.mark.parametrize("algo", ["value_iteration", "policy_iteration"])
def test_tabular_planning_run(tmp_path, run_cli, algo):
    out = tmp_path / algo
    code, stdout, _ = run_cli(["tabular", "--env", "CliffWalking", "--algo", algo,
                               "--gamma", "1", "--out", str(out)])
    assert code == 0
    assert "V(start) = -13.000000" in stdout
    for name in ("config.json", "metrics.csv", "q_table.npy", "v.npy", "policy.npy",
                 "policy.png", "policy.txt"):
        assert (out / name).is_file(), name
    assert np.load(out / "q_table.npy").shape == (48, 4)
    if algo == "policy_iteration":
        assert (out / "policy_iteration.png").is_file()


def test_gridworld_command_reproduces_the_lecture_sequence(tmp_path, run_cli):
    out = tmp_path / "grid"
    code, stdout, _ = run_cli(["gridworld", "--episodes", "100", "--seeds", "4",
                               "--out", str(out)])
    assert code == 0
    for name in ("policy_iteration.png", "q_learning.png", "exploration.png", "gridworld.txt",
                 "config.json"):
        assert (out / name).is_file(), name
    assert "policy iteration step 0 (start: always move right)" in stdout
    assert "0.00 → 0.00 → 0.00 → 0.00 → 0.00 →" in stdout  # the top row under "always right"
    assert "0.48 ↓ 0.53 ↓ 0.59 ↓ 0.66 ↓ 0.73 ↓" in stdout  # the final top row: 0.9^(d-1)
    assert "stable after 4 improvement steps" in stdout
    assert "greedy only (eps=0): reached the goal in 0.0 of 100 episodes" in stdout


def test_installed_entry_point_runs(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "qlearn.cli", "tabular", "--env", "FrozenLake-4x4",
         "--total-steps", "2000", "--out", str(out)],
        capture_output=True, text=True, timeout=600, env={**os.environ, "QLEARN_CACHE_DIR": ""})
    assert proc.returncode == 0, proc.stderr
    assert (out / "q_table.npy").is_file()
    assert "Traceback" not in proc.stderr
