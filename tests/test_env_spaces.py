"""The spaces of an env a user brings to the host loop: Box observations of any shape and
Discrete ones (one-hot) train; Dict and Tuple observations and MultiDiscrete actions are
refused in one line naming the wrapper to apply; a ``reset`` or ``step`` of the wrong
shape or type fails in one line naming the env, the call and the value."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import qlearn
from qlearn.errors import ConfigError

pytestmark = pytest.mark.unit

SHORT = dict(total_steps=400, learning_starts=100, eval_period=400, num_envs=4,
             buffer_size=500, num_eval_episodes=2, num_heldout_states=8, hidden_sizes=(16,))


class _Env(gym.Env):
    """Five steps of nothing; its spaces and results are set per test."""

    def __init__(self, observation_space, action_space=None, obs=None, reward=0.0,
                 reset_result=None):
        self.observation_space = observation_space
        self.action_space = action_space or gym.spaces.Discrete(2)
        self._obs = observation_space.sample() if obs is None else obs
        self._reward, self._reset_result, self._t = reward, reset_result, 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        if self._reset_result is not None:
            return self._reset_result
        return self.observation_space.sample(), {}

    def step(self, action):
        self._t += 1
        return self._obs, self._reward, False, self._t >= 5, {}


def test_discrete_observations_are_one_hot_and_box_of_any_shape_trains(tmp_path):
    result = qlearn.train(env="FrozenLake-v1", loop="host", out=tmp_path / "lake", **SHORT)
    assert result.metrics and np.isfinite(result.metrics[-1]["eval_return_mean"])
    act = result.policy()
    assert act(np.eye(16, dtype=np.float32)[0]) in (0, 1, 2, 3)
    grid = gym.spaces.Box(0.0, 1.0, (3, 4, 2), np.float32)
    images = qlearn.train(env=lambda: _Env(grid), **SHORT)
    assert images.metrics[-1]["eval_return_mean"] == 0.0

    class Local(_Env):  # a class without an import path is called, not copied
        def __init__(self):
            super().__init__(gym.spaces.Box(0.0, 1.0, (2,), np.float32))

    local = qlearn.train(env=Local, **SHORT)
    assert local.train_config.env == f"given:{__name__}.{Local.__qualname__}"


@pytest.mark.parametrize("space,kind", [
    (gym.spaces.Dict({"a": gym.spaces.Box(0, 1, (2,))}), "Dict"),
    (gym.spaces.Tuple((gym.spaces.Discrete(3), gym.spaces.Discrete(2))), "Tuple")])
def test_dict_and_tuple_observations_name_the_wrapper(space, kind):
    with pytest.raises(ConfigError) as refused:
        qlearn.train(env=lambda: _Env(space), **SHORT)
    message = str(refused.value)
    assert f"has a {kind} observation space" in message
    assert message.endswith("apply gymnasium.wrappers.FlattenObservation")
    assert "\n" not in message


def test_multidiscrete_actions_are_refused_in_one_line():
    space = gym.spaces.Box(0.0, 1.0, (2,), np.float32)
    with pytest.raises(ConfigError, match=r"has a MultiDiscrete action space; qlearn takes "
                                          r"Discrete or Box actions"):
        qlearn.train(env=lambda: _Env(space, gym.spaces.MultiDiscrete([2, 3])), **SHORT)


def test_wrong_results_name_the_env_the_call_and_the_value():
    box = gym.spaces.Box(0.0, 1.0, (2,), np.float32)
    with pytest.raises(ConfigError, match=r"step\(action\) returned an observation of shape "
                                          r"\(3,\)"):
        qlearn.train(env=lambda: _Env(box, obs=np.zeros(3, np.float32)), **SHORT)
    with pytest.raises(ConfigError, match=r"reset\(\) returned array\(\[0\., 0\.\]"
                                          r".*; Gymnasium's API returns \(obs, info\)"):
        qlearn.train(env=lambda: _Env(box, reset_result=np.zeros(2, np.float32)), **SHORT)
    with pytest.raises(ConfigError, match=r"returned reward array\(\[1\., 1\.\]\); it must be"):
        qlearn.train(env=lambda: _Env(box, reward=np.ones(2)), **SHORT)
