"""QR-DQN and IQN as DQN with a quantile value head: losses through the agent by hand, the
network's shapes, acting and greedy evaluation, the refused options, probes with known
Q-values, both loops, resume, and vmapped seeds."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qlearn
from qlearn.agents.dqn import DQN, hyperparams
from qlearn.agents.quantile_configs import IQNConfig, QRDQNConfig
from qlearn.errors import ConfigError
from qlearn.replay.uniform import Transition, Window


def _window(obs_dim=1):
    """One one-step window: obs 0, action 0, reward 1, discount 0.5, next obs 0."""
    zeros = jnp.zeros((1, obs_dim))
    transitions = Transition(obs=zeros, action=jnp.array([0]), reward=jnp.array([1.0]),
                             discount=jnp.array([0.5]), next_obs=zeros,
                             action_prob=jnp.array([1.0]), last=jnp.array([False]))
    return Window(jax.tree_util.tree_map(lambda x: x[:, None], transitions),
                  jnp.zeros((1, 1), bool))


@pytest.mark.unit
def test_qr_dqn_loss_by_hand():
    # No hidden layer and obs 0: every state's quantiles are the bias, [A=2, N=2]:
    # action 0 (0, 1), action 1 (2, 4). Means 0.5 and 3: the target takes action 1, so
    # the target quantiles are 1 + 0.5 (2, 4) = (2, 3). The taken action 0 has quantiles
    # (0, 1) at the midpoints (0.25, 0.75). u_ij = target_j - pred_i, all > 0:
    #   i = 0: u = (2, 3), Huber(kappa 1) = (1.5, 2.5), mean 2.0, x 0.25 -> 0.5
    #   i = 1: u = (1, 2), Huber = (0.5, 1.5), mean 1.0, x 0.75 -> 0.75
    # loss = 0.5 + 0.75 = 1.25 (summed over i, divided by kappa = 1).
    config = dataclasses.replace(QRDQNConfig(num_quantiles=2, double_q=False), hidden_sizes=())
    agent = DQN(config, num_actions=2)
    params = {"params": {"Dense_0": {"kernel": jnp.zeros((1, 4)),
                                     "bias": jnp.array([0.0, 1.0, 2.0, 4.0])}}}
    loss, errors = agent.loss(params, params, hyperparams(config), _window())
    assert float(loss) == pytest.approx(1.25, rel=1e-6)
    np.testing.assert_allclose(errors, [1.25], rtol=1e-6)
    np.testing.assert_allclose(agent.q_values(params, jnp.zeros((1, 1))), [[0.5, 3.0]])
    # kappa 2: each term is the Huber loss over kappa, 0.25 u^2 (|u| <= 2) or |u| - 1:
    #   i = 0: u = (2, 3) -> (1.0, 2.0), mean 1.5, x 0.25 -> 0.375
    #   i = 1: u = (1, 2) -> (0.25, 1.0), mean 0.625, x 0.75 -> 0.46875; total 0.84375
    loss2, _ = agent.loss(params, params, {**hyperparams(config), "kappa": jnp.float32(2.0)},
                          _window())
    assert float(loss2) == pytest.approx(0.84375, rel=1e-6)


@pytest.mark.unit
def test_iqn_network_takes_fractions_and_q_is_their_mean():
    agent = DQN(IQNConfig(hidden_sizes=(8,), quantile_embedding_dim=4), num_actions=3)
    state = agent.init(jax.random.PRNGKey(0), jnp.zeros(2), hyperparams(agent.config))
    obs = jnp.ones((5, 2))
    taus = jnp.tile(jnp.array([0.1, 0.5, 0.9]), (5, 1))
    out = agent.outputs(state.params, obs, fractions=taus)
    assert out.shape == (5, 3, 3)  # [batch, actions, fractions]
    np.testing.assert_allclose(agent.q_values(state.params, obs, fractions=taus),
                               out.mean(axis=-1), rtol=1e-6)
    # a fraction's quantiles do not depend on the other fractions beside it
    alone = agent.outputs(state.params, obs, fractions=taus[:, 1:2])
    np.testing.assert_allclose(alone[..., 0], out[..., 1], rtol=1e-5, atol=1e-6)
    # greedy evaluation is deterministic: the K midpoints
    actions, values = agent.greedy(state.params, obs)
    again, _ = agent.greedy(state.params, obs)
    np.testing.assert_array_equal(actions, again)
    mids = jnp.tile((jnp.arange(8) + 0.5) / 8, (5, 1))
    np.testing.assert_allclose(values, agent.q_values(state.params, obs, fractions=mids).max(-1),
                               rtol=1e-6)
    assert "fraction_embedding" in state.params["params"]


@pytest.mark.unit
def test_iqn_cvar_acts_on_the_lower_tail():
    # Quantiles that grow with tau: action 1's are the same as action 0's plus a spread,
    # larger at high tau. Risk-neutral it prefers action 1; CVaR(0.1) looks at the lowest
    # tenth, where action 1 is worse.
    from qlearn.core import value_heads

    head = value_heads.ImplicitQuantileHead(4, 4, 64, "cvar", 0.1)
    taus = head.fractions(jax.random.PRNGKey(1), 1, value_heads.ACT)
    assert float(taus.max()) <= 0.1
    neutral = value_heads.ImplicitQuantileHead(4, 4, 64, "neutral", 0.1)
    assert float(neutral.fractions(jax.random.PRNGKey(1), 1, value_heads.ACT).max()) > 0.5


@pytest.mark.unit
def test_iqn_loss_uses_n_and_n_prime_fractions():
    config = IQNConfig(hidden_sizes=(8,), num_tau_samples=3, num_tau_prime_samples=5,
                       num_quantile_samples=2, double_q=True)
    agent = DQN(config, num_actions=2)
    state = agent.init(jax.random.PRNGKey(0), jnp.zeros(1), hyperparams(config))
    window = _window()
    y = agent.targets(state.params, state.target_params, hyperparams(config), window)
    assert y.shape == (1, 5)  # N' target quantiles
    keys = tuple(jax.random.split(jax.random.PRNGKey(3), 3))
    loss_a, _ = agent.loss(state.params, state.target_params, hyperparams(config), window,
                           fraction_keys=keys)
    loss_b, _ = agent.loss(state.params, state.target_params, hyperparams(config), window,
                           fraction_keys=keys)
    loss_c, _ = agent.loss(state.params, state.target_params, hyperparams(config), window,
                           fraction_keys=tuple(jax.random.split(jax.random.PRNGKey(4), 3)))
    assert float(loss_a) == float(loss_b) and float(loss_a) != float(loss_c)
    new, stats = agent.update(state, hyperparams(config), window)
    assert np.isfinite(float(stats["loss"])) and not np.array_equal(new.noise_key, state.noise_key)


@pytest.mark.edge
@pytest.mark.parametrize("cls, options, field", [
    (QRDQNConfig, dict(distributional=True), "distributional"),
    (IQNConfig, dict(distributional=True), "distributional"),
    (QRDQNConfig, dict(n_step=3, multi_step_correction="retrace"), "multi_step_correction"),
    (IQNConfig, dict(target_epsilon=0.1), "target_epsilon"),
    (IQNConfig, dict(noisy_nets=True), "noisy_nets"),
    (QRDQNConfig, dict(num_quantiles=0), "num_quantiles"),
    (QRDQNConfig, dict(kappa=-1.0), "kappa"),
    (IQNConfig, dict(risk="optimistic"), "risk"),
    (IQNConfig, dict(risk="cvar", risk_eta=1.5), "risk_eta"),
    (IQNConfig, dict(num_tau_samples=0), "num_tau_samples"),
])
def test_refused_quantile_options_are_one_line_errors(cls, options, field):
    with pytest.raises(ConfigError) as error:
        cls(**options).validate()
    assert error.value.field == field and "\n" not in str(error.value)


PROBE = dict(hidden_sizes=(32,), learning_rate=3e-3, gamma=0.9, batch_size=32,
             buffer_size=2_000, learning_starts=200, train_period=4, target_update_period=40,
             epsilon_decay_steps=2_000, epsilon_end=0.2, norm="none",
             learning_rate_decay=False)


def _probe_q(config, env_id, obs, total_steps=8_000):
    result = qlearn.train(config, env=env_id, seeds=1, total_steps=total_steps,
                          eval_period=total_steps, num_envs=4, num_eval_episodes=2,
                          num_heldout_states=8)
    agent = DQN(config, num_actions=2 if env_id == "Probe-RewardByAction" else 1)
    params = jax.tree_util.tree_map(lambda x: x[0], result.params)
    return np.asarray(agent.q_values(params, jnp.asarray(obs, jnp.float32)))


@pytest.mark.learning
@pytest.mark.parametrize("cls", [QRDQNConfig, IQNConfig])
def test_quantile_heads_learn_two_step_discounting_and_reward_by_action(cls):
    q = _probe_q(cls(**PROBE), "Probe-TwoStep", [[1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(q[:, 0], [0.9, 1.0], atol=0.05)
    q = _probe_q(cls(**PROBE), "Probe-RewardByAction", [[0.0]])
    np.testing.assert_allclose(q[0], [-1.0, 1.0], atol=0.05)


@pytest.mark.learning
def test_qr_dqn_truncation_bootstraps():
    # Truncation is not termination: Q = 1 / (1 - gamma) = 10, every quantile at 10.
    config = QRDQNConfig(**PROBE, num_quantiles=8)
    q = _probe_q(config, "Probe-TimeLimit", [[0.0]], total_steps=20_000)
    assert q[0, 0] == pytest.approx(10.0, rel=0.05)


@pytest.mark.edge
@pytest.mark.slow
@pytest.mark.parametrize("cls", [QRDQNConfig, IQNConfig])
def test_every_dqn_option_combines_and_vmapped_seeds_resume_exactly(cls, tmp_path):
    from tests.conftest import assert_resume_is_exact

    config = cls(hidden_sizes=(16,), batch_size=16, buffer_size=1_024, learning_starts=256,
                 double_q=True, n_step=3, prioritized_replay=True, dueling=True)
    whole = assert_resume_is_exact(config, tmp_path, 512, env="CartPole-v1", seeds=2,
                                   num_envs=8, total_steps=1_536, eval_period=512,
                                   checkpoint_period=512, num_eval_episodes=2,
                                   num_heldout_states=8)
    assert all(np.isfinite(row["loss"]) for row in whole.metrics)
    kernels = np.asarray(whole.params["params"]["Dense_0"]["kernel"])
    assert not np.allclose(kernels[0], kernels[1])  # the seeds differ


@pytest.mark.edge
@pytest.mark.slow
@pytest.mark.parametrize("cls", [QRDQNConfig, IQNConfig])
def test_host_loop_trains_and_evaluates_the_quantile_heads(cls, tmp_path):
    config = cls(hidden_sizes=(16,), batch_size=16, buffer_size=512, learning_starts=64,
                 train_period=4, n_step=2, prioritized_replay=True)
    result = qlearn.train(config, env="CartPole-v1", loop="host", num_envs=4,
                          total_steps=512, eval_period=256, num_eval_episodes=2,
                          num_heldout_states=8, out=tmp_path / "run")
    assert result.train_config.loop == "host"
    assert all(np.isfinite(row["loss"]) for row in result.metrics)
    returns = qlearn.evaluate(tmp_path / "run", episodes=2)
    assert returns.shape == (1, 2) and (returns >= 1).all()
