"""DQN agent: targets through the networks by hand, target updates, traced hyperparameters,
jit parity, and distinct seeds."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qlearn
from qlearn.agents.dqn import DQN, DQNConfig, hyperparams
from qlearn.loops import skeleton
from qlearn.loops.jax_native import TrainConfig, make_trainer, seed_keys
from qlearn.replay.uniform import Transition, Window


def _linear_params(w, b):
    """Params of a network with no hidden layer: Q = obs @ w + b."""
    return {"params": {"Dense_0": {"kernel": jnp.asarray(w, jnp.float32),
                                   "bias": jnp.asarray(b, jnp.float32)}}}


@pytest.fixture
def linear_agent():
    # hidden_sizes=() is not a valid user config but gives a linear Q = obs @ W + b,
    # whose targets are easy to compute by hand.
    return DQN(dataclasses.replace(DQNConfig(), hidden_sizes=(), loss="squared", double_q=False),
               num_actions=2)


def _batch():
    """Two one-step windows ([batch, n=1, ...])."""
    transitions = Transition(obs=jnp.array([[1.0, 0.0], [0.0, 1.0]]), action=jnp.array([0, 1]),
                             reward=jnp.array([1.0, 0.0]), discount=jnp.array([0.9, 0.0]),
                             next_obs=jnp.array([[0.0, 1.0], [1.0, 1.0]]),
                             action_prob=jnp.array([1.0, 1.0]), last=jnp.array([False, True]))
    return Window(jax.tree_util.tree_map(lambda x: x[:, None], transitions),
                  jnp.zeros((2, 1), bool))


@pytest.mark.unit
def test_dqn_loss_by_hand(linear_agent):
    online = _linear_params([[1.0, 2.0], [3.0, 4.0]], [0.0, 0.0])
    target = _linear_params([[0.0, 5.0], [2.0, 1.0]], [0.0, 0.0])
    loss, td = linear_agent.loss(online, target, hyperparams(linear_agent.config), _batch())
    # sample 0: q_tm1 = [1, 2], a = 0 -> 1; target net at s' = [2, 1] -> max 2;
    #           y = 1 + 0.9 * 2 = 2.8; td = 1.8
    # sample 1: q_tm1 = [3, 4], a = 1 -> 4; discount 0 -> y = 0; td = -4
    np.testing.assert_allclose(td, [1.8, -4.0], rtol=1e-6)
    assert float(loss) == pytest.approx((0.5 * 1.8**2 + 0.5 * 16.0) / 2, rel=1e-6)


@pytest.mark.unit
def test_double_dqn_loss_by_hand():
    agent = DQN(dataclasses.replace(DQNConfig(), hidden_sizes=(), loss="squared",
                                    double_q=True), num_actions=2)
    online = _linear_params([[1.0, 2.0], [3.0, 4.0]], [0.0, 0.0])
    target = _linear_params([[0.0, 5.0], [2.0, 1.0]], [0.0, 0.0])
    _, td = agent.loss(online, target, hyperparams(agent.config), _batch())
    # sample 0: online at s' = [3, 4] selects action 1; target evaluates [2, 1][1] = 1;
    #           y = 1 + 0.9 * 1 = 1.9; td = 1.9 - 1 = 0.9
    np.testing.assert_allclose(td, [0.9, -4.0], rtol=1e-6)


@pytest.mark.unit
def test_target_update_hard_copy_and_polyak(linear_agent):
    hp = hyperparams(linear_agent.config)
    state = linear_agent.init(jax.random.PRNGKey(0), jnp.zeros(2), hp)
    online = _linear_params([[1.0, 1.0], [1.0, 1.0]], [1.0, 1.0])
    zero = _linear_params(np.zeros((2, 2)), np.zeros(2))
    state = state.replace(params=online, target_params=zero)
    hard = linear_agent.update_target(state, hp)
    np.testing.assert_allclose(hard.target_params["params"]["Dense_0"]["kernel"], np.ones((2, 2)))
    soft = linear_agent.update_target(state, {**hp, "tau": jnp.float32(0.25)})
    np.testing.assert_allclose(soft.target_params["params"]["Dense_0"]["bias"], [0.25, 0.25])


@pytest.mark.edge
def test_update_is_the_same_with_and_without_jit():
    agent = DQN(DQNConfig(hidden_sizes=(8,)), num_actions=2)
    hp = hyperparams(agent.config)
    state = agent.init(jax.random.PRNGKey(1), jnp.zeros(2), hp)
    eager_state, eager = agent.update(state, hp, _batch())
    jit_state, jitted = jax.jit(agent.update)(state, hp, _batch())
    for name in ("loss", "abs_td"):
        assert float(eager[name]) == pytest.approx(float(jitted[name]), rel=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(eager_state), jax.tree_util.tree_leaves(jit_state)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


@pytest.mark.edge
def test_learning_rate_is_traced_so_a_sweep_does_not_recompile():
    agent = DQN(DQNConfig(hidden_sizes=(8,)), num_actions=2)
    hp = hyperparams(agent.config)
    state = agent.init(jax.random.PRNGKey(1), jnp.zeros(2), hp)
    step = jax.jit(agent.update)
    small, _ = step(state, {**hp, "learning_rate": jnp.float32(1e-4)}, _batch())
    large, _ = step(state, {**hp, "learning_rate": jnp.float32(1e-1)}, _batch())
    assert step._cache_size() == 1
    delta_small = jax.tree_util.tree_map(lambda a, b: jnp.abs(a - b).max(), small.params,
                                         state.params)
    delta_large = jax.tree_util.tree_map(lambda a, b: jnp.abs(a - b).max(), large.params,
                                         state.params)
    assert max(jax.tree_util.tree_leaves(delta_large)) > 100 * max(
        jax.tree_util.tree_leaves(delta_small))


@pytest.mark.edge
def test_vmapped_seeds_give_different_parameters_and_returns():
    agent_config = DQNConfig(hidden_sizes=(32,), learning_starts=500, buffer_size=5_000)
    train_config = TrainConfig(env="CartPole-v1", total_steps=4_000, eval_period=2_000,
                               num_seeds=3, num_eval_episodes=5, num_heldout_states=16)
    trainer = make_trainer(agent_config, train_config)
    runner, metrics = jax.jit(jax.vmap(trainer, in_axes=(0, None)))(
        seed_keys(train_config), hyperparams(agent_config))
    kernels = np.asarray(runner.agent.params["params"]["Dense_0"]["kernel"])
    assert not np.allclose(kernels[0], kernels[1]) and not np.allclose(kernels[1], kernels[2])
    returns = np.asarray(metrics["train_episode_return"])  # [seeds, chunks]
    assert len({tuple(r) for r in returns.round(4)}) == 3
    # the runner keeps each seed's best evaluation and its parameters
    np.testing.assert_allclose(runner.book.best_eval_return,
                               np.max(metrics["eval_return_mean"], axis=1))


@pytest.mark.unit
def test_the_init_program_splits_each_seeds_key_from_the_base_seed():
    # init_state passes the base seed and splits PRNGKey(seed) inside the program; the
    # state must be the init of each of seed_keys' keys, bit for bit (compiled alike:
    # the backend's optimisation level moves the held-out states' last bits)
    agent_config = DQNConfig(hidden_sizes=(8,), buffer_size=256)
    train_config = TrainConfig(env="CartPole-v1", total_steps=1_000, eval_period=1_000,
                               num_seeds=3, seed=12345, num_heldout_states=4)
    trainer = make_trainer(agent_config, train_config)
    hp = hyperparams(agent_config)
    state = trainer.init_state(hp)
    expected = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)),
                       compiler_options=skeleton.RUN_ONCE_COMPILER_OPTIONS)(
        seed_keys(train_config), hp)
    assert jax.tree.structure(state) == jax.tree.structure(expected)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(expected)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert not np.array_equal(state.key[0], state.key[1])


@pytest.mark.edge
def test_api_policy_acts_greedily_on_single_and_batched_observations():
    result = qlearn.train(DQNConfig(hidden_sizes=(8,), learning_starts=100, buffer_size=500),
                          env="Probe-RewardByAction", total_steps=2_000, eval_period=1_000,
                          num_envs=4,
                          num_eval_episodes=2, num_heldout_states=4)
    act = result.policy()
    one = act(jnp.zeros(1))  # NumPy in, as Gymnasium's step takes it: a Python int
    assert type(one) is int and one == 1  # reward +1 for action 1
    batch = act(np.zeros((3, 1), np.float32))
    assert isinstance(batch, np.ndarray) and batch.dtype.kind == "i"
    np.testing.assert_array_equal(batch, [1, 1, 1])
    assert result.metrics[-1]["eval_return_mean"] == pytest.approx(1.0)
