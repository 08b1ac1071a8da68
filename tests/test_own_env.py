"""An environment the user brings: a Gymnasium id in ``module:Id`` form, whose module
registers it, and an env factory or gymnax class by import path, trained, evaluated and
resumed from a fresh process; in Python an env object without an import path (a
lambda, an instance, a vector env, a gymnax env), which evaluate and resume ask for
again; an env constructor without ``render_mode``; a module that cannot be imported is
one line."""

import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.edge

MODULE = "qlearn_test_corridor"
ENV = f"{MODULE}:QlearnCorridor-v0"
CORRIDOR = textwrap.dedent('''
    import gymnasium as gym
    import numpy as np


    class Corridor(gym.Env):
        """Eight cells in a row, reward 1 for reaching the last; its constructor takes no
        render_mode (gym.make passes one only when asked to)."""

        observation_space = gym.spaces.Box(0.0, 1.0, (8,), np.float32)
        action_space = gym.spaces.Discrete(2)

        def __init__(self):
            self.pos = 0

        def _obs(self):
            obs = np.zeros(8, np.float32)
            obs[self.pos] = 1.0
            return obs

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            self.pos = 0
            return self._obs(), {}

        def step(self, action):
            self.pos = max(0, min(7, self.pos + (1 if action == 1 else -1)))
            done = self.pos == 7
            return self._obs(), float(done), done, False, {}


    gym.register("QlearnCorridor-v0", entry_point=Corridor, max_episode_steps=30)


    def make():
        """A factory: the corridor with its step limit."""
        return gym.wrappers.TimeLimit(Corridor(), 30)


    from gymnax.environments.classic_control.cartpole import CartPole


    class Pole(CartPole):
        """A gymnax env class of the user's own."""
''')
FLAGS = ["--total-steps", "1200", "--eval-period", "400", "--checkpoint-period", "400",
         "--num-envs", "4", "--learning-starts", "100", "--buffer-size", "1000",
         "--num-eval-episodes", "2", "--num-heldout-states", "8", "--hidden-sizes", "16",
         "--no-progress"]


@pytest.fixture
def corridor(tmp_path, monkeypatch):
    folder = tmp_path / "module"
    folder.mkdir()
    (folder / f"{MODULE}.py").write_text(CORRIDOR)
    monkeypatch.syspath_prepend(str(folder))
    return folder


def _fresh(argv, module_dir):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(module_dir),
                                                        os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "qlearn", *map(str, argv)],
                          capture_output=True, text=True, env=env, timeout=600)


def test_a_module_id_trains_evaluates_and_resumes_in_a_fresh_process(corridor, tmp_path,
                                                                   run_cli):
    import qlearn

    out = tmp_path / "run"
    code, _, err = run_cli(["train", "--env", ENV, *FLAGS, "--out", out])
    assert code == 0, err
    config = qlearn.load(out)
    assert config.train_config.env == ENV and config.train_config.loop in ("auto", "host")
    done = _fresh(["evaluate", out, "--episodes", "2"], corridor)
    assert done.returncode == 0 and "all seeds: mean" in done.stdout, done.stderr
    # a run cut at its checkpoint of step 400 continues in a fresh process
    cut = tmp_path / "cut"
    with pytest.raises(_Cut):
        qlearn.train(env=ENV, out=cut, on_chunk=lambda rows: _raise_at(rows, 400),
                     **_options())
    resumed = _fresh(["train", "--resume", cut, "--no-progress"], corridor)
    assert resumed.returncode == 0 and "at step 1200" in resumed.stdout, resumed.stderr


class _Cut(Exception):
    pass


def _raise_at(rows, step):
    if rows[0]["step"] >= step:
        raise _Cut


def _options():
    return dict(total_steps=1200, eval_period=400, checkpoint_period=400, num_envs=4,
                learning_starts=100, buffer_size=1000, num_eval_episodes=2,
                num_heldout_states=8, hidden_sizes=(16,))


def test_a_module_that_cannot_be_imported_is_one_line(tmp_path, run_cli):
    out = tmp_path / "run"
    code, _, err = run_cli(["train", "--env", "no_such_module_xyz:Corridor-v0", "--out", out])
    assert code == 2 and err.strip() == (
        "qlearn: error: --env='no_such_module_xyz:Corridor-v0': its module "
        "'no_such_module_xyz' cannot be imported (No module named 'no_such_module_xyz')")
    assert not out.exists()


def test_an_env_factory_by_import_path_is_rebuilt_in_a_fresh_process(corridor, tmp_path):
    import importlib

    import qlearn

    module = importlib.import_module(MODULE)
    out = tmp_path / "run"
    result = qlearn.train(env=module.make, out=out, **_options())  # the function itself
    assert result.train_config.env == f"{MODULE}:make"  # config.json names it
    assert result.train_config.loop == "host"
    done = _fresh(["evaluate", out, "--episodes", "2"], corridor)
    assert done.returncode == 0 and "all seeds: mean" in done.stdout, done.stderr
    # a gymnax env class by import path: the JAX-native loop, and a fresh process too
    pole = tmp_path / "pole"
    done = _fresh(["train", "--env", f"{MODULE}:Pole", "--total-steps", "1000",
                   "--no-progress", "--out", pole], corridor)
    assert done.returncode == 0, done.stderr
    assert qlearn.load(pole).train_config.loop == "jax_native"
    done = _fresh(["evaluate", pole, "--episodes", "2"], corridor)
    assert done.returncode == 0 and "all seeds: mean" in done.stdout, done.stderr


def test_env_objects_without_an_import_path_are_asked_for_again(corridor, tmp_path):
    import importlib

    import gymnasium as gym
    import numpy as np

    import qlearn
    from qlearn.errors import RunFolderError

    module = importlib.import_module(MODULE)
    cut = tmp_path / "cut"
    factory = lambda: module.make()  # noqa: E731  (a lambda: no import path)
    with pytest.raises(_Cut):
        qlearn.train(env=factory, out=cut, on_chunk=lambda rows: _raise_at(rows, 400),
                     **_options())
    with pytest.raises(RunFolderError, match=r"env object given in Python .*<lambda>\); "
                                             r"pass it again \(env=\.\.\.\)"):
        qlearn.resume(cut)
    done = _fresh(["train", "--resume", cut], corridor)  # one line, status 2
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    result = qlearn.resume(cut, env=factory)
    assert result.metrics[-1]["step"] == 1200
    assert qlearn.evaluate(cut, episodes=2, env=module.make).shape == (1, 2)
    assert isinstance(qlearn.load(cut, env=factory).policy()(np.eye(8, dtype=np.float32)[0]),
                      int)
    # an instance (copied for each env) and a vector env (its own env count) train too
    instance = qlearn.train(env=module.make(), out=tmp_path / "instance", **_options())
    assert instance.train_config.env.startswith("given:") and instance.metrics
    vector = gym.vector.SyncVectorEnv([module.make] * 2,
                                      autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    options = {**_options(), "num_envs": None, "learning_starts": 64}
    trained = qlearn.train(env=vector, out=tmp_path / "vector", train_period=2, **options)
    assert trained.train_config.num_envs == 2 and trained.metrics[-1]["step"] >= 1200
    # a gymnax env instance: the JAX-native loop
    pole = module.Pole()
    run = qlearn.train(env=(pole, pole.default_params), out=tmp_path / "pole",
                       total_steps=1000, learning_starts=200)
    assert run.train_config.loop == "jax_native"
    assert qlearn.evaluate(tmp_path / "pole", episodes=2, env=pole).shape == (1, 2)
