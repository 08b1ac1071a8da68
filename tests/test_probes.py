"""Tier 3: probe environments with known Q-values; truncation bootstraps, termination does not."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import qlearn
from qlearn.agents.dqn import DQN

pytestmark = pytest.mark.learning

GAMMA = 0.9
PROBE_CONFIG = qlearn.DQNConfig(
    hidden_sizes=(32,), learning_rate=3e-3, gamma=GAMMA, batch_size=32, buffer_size=2_000,
    learning_starts=200, train_period=4, num_gradient_steps=1, target_update_period=40,
    loss="squared", epsilon_decay_steps=2_000, epsilon_end=0.2,
    norm="none", learning_rate_decay=False)  # a constant step: the probes test the targets


def _q(env_id, obs, total_steps=8_000, config=PROBE_CONFIG):
    result = qlearn.train(config, env=env_id, seeds=1, total_steps=total_steps,
                          eval_period=total_steps, num_envs=4, num_eval_episodes=2,
                          num_heldout_states=8)
    agent = DQN(config, num_actions=2 if env_id == "Probe-RewardByAction" else 1)
    params = jax_tree_first(result.params)
    return np.asarray(agent.q_values(params, jnp.asarray(obs, jnp.float32)))


def jax_tree_first(tree):
    import jax

    return jax.tree_util.tree_map(lambda x: x[0], tree)


def test_constant_reward():
    q = _q("Probe-Constant", [[0.0]])
    assert q[0, 0] == pytest.approx(1.0, abs=0.05)


def test_reward_by_observation():
    q = _q("Probe-RewardByObs", [[-1.0], [1.0]])
    np.testing.assert_allclose(q[:, 0], [-1.0, 1.0], atol=0.05)


def test_two_step_discounting():
    q = _q("Probe-TwoStep", [[1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(q[:, 0], [GAMMA, 1.0], atol=0.05)


def test_reward_by_action():
    q = _q("Probe-RewardByAction", [[0.0]])
    np.testing.assert_allclose(q[0], [-1.0, 1.0], atol=0.05)


def test_time_limit_truncation_bootstraps():
    # Truncation is not termination: Q = 1 / (1 - gamma) = 10.
    q = _q("Probe-TimeLimit", [[0.0]], total_steps=20_000)
    assert q[0, 0] == pytest.approx(1.0 / (1.0 - GAMMA), rel=0.05)


def test_termination_does_not_bootstrap():
    # The same rewards, but the episode terminates after 5 steps: Q = 1 / (1 - 0.8 gamma).
    q = _q("Probe-Terminate5", [[0.0]], total_steps=20_000)
    assert q[0, 0] == pytest.approx(1.0 / (1.0 - 0.8 * GAMMA), rel=0.05)


@pytest.mark.parametrize("optimizer, learning_rate, eps", [("rmsprop", 1e-3, 0.01),
                                                           ("radam", 3e-3, 1e-8)])
def test_two_step_discounting_with_each_other_optimizer(optimizer, learning_rate, eps):
    config = dataclasses.replace(PROBE_CONFIG, optimizer=optimizer,
                                 learning_rate=learning_rate, adam_eps=eps)
    q = _q("Probe-TwoStep", [[1.0, 0.0], [0.0, 1.0]], config=config)
    np.testing.assert_allclose(q[:, 0], [GAMMA, 1.0], atol=0.05)
