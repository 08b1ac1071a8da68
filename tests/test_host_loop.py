"""Host loop on Gymnasium envs: episode ends (truncation bootstraps from the final
observation; termination does not; nothing bridges two episodes) in both of Gymnasium's
autoreset modes, determinism, the CLI, and a short CartPole run that learns."""

import json

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import qlearn
from qlearn.cli import main
from qlearn.errors import ConfigError
from qlearn.loops import host

GAMMA = 0.9


class CounterEnv(gym.Env):
    """obs = [t, episode]; t counts steps from 0; terminates when t reaches terminate_at."""

    def __init__(self, terminate_at=None):
        self.observation_space = gym.spaces.Box(0.0, 1e6, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.terminate_at = terminate_at
        self.episode = -1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.episode = 0, self.episode + 1
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        return self._obs(), 1.0, terminated, False, {}

    def _obs(self):
        return np.array([self.t, self.episode], np.float32)


def _factory(terminate_at=None, limit=None):
    def make():
        env = CounterEnv(terminate_at)
        return gym.wrappers.TimeLimit(env, limit) if limit else env
    return make


def _stored(factory, mode, num_envs=2, steps=24):
    agent = qlearn.DQNConfig(batch_size=4, buffer_size=256, learning_starts=10**6, gamma=GAMMA,
                             train_period=num_envs)
    train = qlearn.TrainConfig(env="Counter", loop="host", num_envs=num_envs, total_steps=steps,
                               eval_period=steps, num_eval_episodes=1, num_heldout_states=4)
    envs = SyncVectorEnv([factory] * num_envs, autoreset_mode=mode)
    trainer = host.make_trainer(agent, train, env=factory, train_envs=envs)
    state, history = trainer.run()
    buffer = state.buffer
    size = int(buffer.size)
    storage = jax.tree_util.tree_map(lambda x: np.asarray(x)[:size], buffer.storage)
    return storage, size


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
@pytest.mark.edge
def test_truncation_stores_final_observation_and_bootstraps(mode):
    storage, size = _stored(_factory(limit=3), mode)
    obs, next_obs = storage.obs, storage.next_obs
    # Every transition stays inside one episode and steps t -> t + 1.
    np.testing.assert_array_equal(next_obs[:, 1], obs[:, 1])
    np.testing.assert_array_equal(next_obs[:, 0], obs[:, 0] + 1)
    # The time limit cuts at t = 3: that transition's next_obs is the final observation
    # (t = 3, never a reset one) and it bootstraps (discount gamma, not 0).
    cut = next_obs[:, 0] == 3
    assert cut.sum() >= 4
    np.testing.assert_allclose(storage.discount, GAMMA)
    # SAME_STEP stores every one of the 24 steps' transitions; NEXT_STEP drops each
    # env's reset steps (t = 3 is followed by a step that only resets).
    if mode == AutoresetMode.SAME_STEP:
        assert size == 24
    else:
        assert size == 24 - 2 * (12 // 4)


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
@pytest.mark.edge
def test_termination_does_not_bootstrap(mode):
    storage, _ = _stored(_factory(terminate_at=2), mode)
    np.testing.assert_array_equal(storage.next_obs[:, 1], storage.obs[:, 1])
    np.testing.assert_array_equal(storage.next_obs[:, 0], storage.obs[:, 0] + 1)
    end = storage.next_obs[:, 0] == 2
    assert end.any() and (~end).any()
    np.testing.assert_allclose(storage.discount[end], 0.0)
    np.testing.assert_allclose(storage.discount[~end], GAMMA)


def _short(seed, **options):
    return qlearn.train(env="CartPole-v1", loop="host", total_steps=1_024, eval_period=512,
                        learning_starts=256, num_eval_episodes=2, num_heldout_states=32,
                        seed=seed, **options)


@pytest.mark.edge
def test_same_seed_same_result_and_other_seed_differs():
    a, b, c = _short(0), _short(0), _short(1)
    key = lambda r: [(m["step"], m["eval_return_mean"], m["loss"], m["avg_max_q"])
                     for m in r.metrics]
    assert key(a) == key(b)
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(x, y)
    assert key(a) != key(c)


@pytest.mark.edge
def test_host_loop_options_are_checked():
    with pytest.raises(ConfigError, match="num_seeds"):
        qlearn.api.make_configs(env="CartPole-v1", loop="host", num_seeds=2)
    with pytest.raises(ConfigError, match="env"):
        qlearn.api.make_configs(env="NoSuchEnv-v0")
    with pytest.raises(ConfigError, match="network"):
        qlearn.api.make_configs(env="CartPole-v1", loop="host", network="nature_cnn")
    with pytest.raises(ConfigError, match="loop"):
        qlearn.api.make_configs(env="CartPole-v1", loop="gpu")


@pytest.mark.edge
def test_a_missing_optional_package_is_one_line_naming_the_env(monkeypatch, capsys):
    def make(env_id, **kwargs):  # what gymnasium raises for LunarLander without Box2D
        raise gym.error.DependencyNotInstalled(
            'Box2D is not installed, you can install it by run `pip install swig` followed '
            'by `pip install "gymnasium[box2d]"`')

    monkeypatch.setattr(gym, "make", make)
    assert main(["train", "--env", "LunarLander-v3", "--total-steps", "100"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "".join(lines)
    # the preset note (LunarLander-v3 takes the lunarlander preset), then the error line
    assert lines[:-1] == ["qlearn: env LunarLander-v3 takes preset 'lunarlander' (given options "
                          "override its values; preset 'none' for the plain defaults)"]
    assert lines[-1].startswith("qlearn: error: --env='LunarLander-v3': needs a package")
    assert "qlearn[box2d]" in lines[-1]


@pytest.mark.edge
def test_cli_acrobot_on_the_host_loop_writes_a_run_folder(tmp_path, capsys):
    out = tmp_path / "acrobot"
    code = main(["train", "--env", "Acrobot-v1", "--loop", "host", "--total-steps", "512",
                 "--eval-period", "256", "--learning-starts", "128", "--num-eval-episodes", "1",
                 "--num-heldout-states", "16", "--out", str(out), "--no-progress"])
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["loop"] == "host"
    for name in ("metrics.csv", "checkpoints/final.msgpack", "checkpoints/best.msgpack",
                 "learning_curve.png"):
        assert (out / name).exists(), name
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2  # header + evaluations at 256 and 512
    capsys.readouterr()
    assert main(["evaluate", str(out), "--episodes", "2"]) == 0
    assert "all seeds: mean" in capsys.readouterr().out
    # Resuming a finished run continues nothing and adds no row (tests/test_host_resume.py
    # interrupts and resumes).
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    assert (out / "metrics.csv").read_text().strip().splitlines() == rows


@pytest.mark.slow
@pytest.mark.learning
def test_host_cartpole_learns():
    # Random play lasts about 22 steps. Judged on the end of the run: the mean of the last
    # 3 evaluations (30 greedy episodes over its last 20k steps). The defaults at 30k steps
    # end at 286, 59 and 95 on seeds 0-2 (epsilon is still decaying); these settings' last-3
    # means were 228, 230, 255, 229, 235 and 265 on seeds 0-5.
    result = qlearn.train(env="CartPole-v1", loop="host", total_steps=50_000, eval_period=10_000,
                          learning_rate=1e-3, batch_size=256, epsilon_decay_steps=20_000)
    curve = [(row["step"], row["eval_return_mean"]) for row in result.metrics]
    assert curve[-1][0] == 50_000 and len(curve) == 5, curve
    end = sum(value for _, value in curve[-3:]) / 3
    assert end >= 150, curve
