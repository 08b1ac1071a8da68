"""Rainbow's parts as DQN options (Hessel et al. 2018): dueling heads, noisy nets,
prioritised replay (the sum tree itself is in tests/test_replay_prioritized.py), C51, and
all of them together (learning, resume)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qlearn
from qlearn.agents.dqn import DQN, DQNConfig
from qlearn.cli.flags import flag
from qlearn.core import distributional
from qlearn.errors import ConfigError
from qlearn.networks.catalog import make_network
from qlearn.networks.heads import NoisyDense
from qlearn.replay import uniform
from conftest import assert_resume_is_exact

NETWORK_INPUTS = {"mlp": (3, 4), "minatar_cnn": (3, 10, 10, 4), "nature_cnn": (3, 4, 36, 36)}


# ----- dueling -----------------------------------------------------------------------------
@pytest.mark.unit
@pytest.mark.parametrize("name", sorted(NETWORK_INPUTS))
@pytest.mark.parametrize("num_atoms", [1, 5])
def test_dueling_q_mean_over_actions_is_the_value(name, num_atoms):
    network = make_network(name, 6, (8,), dueling=True, num_atoms=num_atoms)
    obs = jax.random.uniform(jax.random.PRNGKey(0), NETWORK_INPUTS[name]) * 3
    params = network.init(jax.random.PRNGKey(1), obs)
    q, state = network.apply(params, obs, capture_intermediates=True)
    value = state["intermediates"]["value"]["__call__"][0]  # [batch, num_atoms]
    expected_shape = (3, 6) if num_atoms == 1 else (3, 6, num_atoms)
    assert q.shape == expected_shape
    mean = jnp.mean(q.reshape((3, 6, num_atoms)), axis=1)
    np.testing.assert_allclose(mean, value, rtol=1e-5, atol=1e-5)
    # the advantage stream makes actions differ
    assert float(jnp.std(q.reshape((3, 6, num_atoms)), axis=1).min()) > 0


@pytest.mark.unit
def test_plain_networks_keep_their_parameter_names():
    params = make_network("mlp", 2, (8, 8)).init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    assert sorted(params["params"]) == ["Dense_0", "Dense_1", "Dense_2"]
    assert params["params"]["Dense_2"]["kernel"].shape == (8, 2)


# ----- noisy nets --------------------------------------------------------------------------
@pytest.mark.unit
def test_noisy_dense_mean_path_and_noise_by_hand():
    layer = NoisyDense(3)
    x = jnp.array([[1.0, -2.0], [0.5, 4.0]])
    params = layer.init(jax.random.PRNGKey(0), x)["params"]
    mean = x @ params["mu_kernel"] + params["mu_bias"]
    # no "noise" RNG: the mean weights, deterministic
    np.testing.assert_allclose(layer.apply({"params": params}, x), mean, rtol=1e-6)
    np.testing.assert_allclose(layer.apply({"params": params}, x), mean, rtol=1e-6)
    key = jax.random.PRNGKey(7)
    noisy = layer.apply({"params": params}, x, rngs={"noise": key})
    # by hand: the factorised noise of the same key, f(x) = sign(x) sqrt|x|
    # (Flax folds the module path into the stream's key; recover it the same way)
    captured = {}

    class Probe(NoisyDense):
        def __call__(self, x):
            captured["key"] = self.make_rng("noise")
            return x

    Probe(3).apply({"params": params}, x, rngs={"noise": key})
    in_key, out_key = jax.random.split(captured["key"])
    f = lambda e: jnp.sign(e) * jnp.sqrt(jnp.abs(e))
    eps_in, eps_out = f(jax.random.normal(in_key, (2,))), f(jax.random.normal(out_key, (3,)))
    kernel = params["mu_kernel"] + params["sigma_kernel"] * jnp.outer(eps_in, eps_out)
    bias = params["mu_bias"] + params["sigma_bias"] * eps_out
    np.testing.assert_allclose(noisy, x @ kernel + bias, rtol=1e-5, atol=1e-6)
    other = layer.apply({"params": params}, x, rngs={"noise": jax.random.PRNGKey(8)})
    assert not np.allclose(noisy, mean) and not np.allclose(noisy, other)


@pytest.mark.unit
def test_noisy_sigma_init_is_sigma0_over_sqrt_fan_in():
    agent = DQN(DQNConfig(hidden_sizes=(16,), noisy_nets=True, noisy_sigma0=0.5), 2)
    hyperparams = qlearn.agents.dqn.hyperparams(agent.config)
    state = agent.init(jax.random.PRNGKey(0), jnp.zeros(4), hyperparams)
    layers = state.params["params"]
    np.testing.assert_allclose(layers["NoisyDense_0"]["sigma_kernel"], 0.5 / np.sqrt(4))
    np.testing.assert_allclose(layers["NoisyDense_1"]["sigma_bias"], 0.5 / np.sqrt(16))
    bound = 1 / np.sqrt(16)
    assert np.all(np.abs(layers["NoisyDense_1"]["mu_kernel"]) <= bound)
    assert state.noise_key is not None


@pytest.mark.edge
def test_noisy_agent_acts_with_noise_and_evaluates_with_the_mean():
    config = DQNConfig(hidden_sizes=(16,), noisy_nets=True, epsilon_start=0.0,
                       epsilon_end=0.0)
    agent = DQN(config, 4)
    hyperparams = qlearn.agents.dqn.hyperparams(config)
    state = agent.init(jax.random.PRNGKey(0), jnp.zeros(3), hyperparams)
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 3))
    greedy_1, q_1 = agent.greedy(state.params, obs, jax.random.PRNGKey(2), hyperparams)
    greedy_2, q_2 = agent.greedy(state.params, obs, jax.random.PRNGKey(3), hyperparams)
    np.testing.assert_array_equal(q_1, q_2)
    acts = [agent.act(state, hyperparams, jax.random.PRNGKey(k), obs, 0)[0] for k in range(4)]
    assert any(not np.array_equal(a, acts[0]) for a in acts[1:])
    # the learner's noise key moves on with every update
    window = _window(obs[:8], jnp.zeros(8, jnp.int32), jnp.ones(8))
    new_state, _ = agent.update(state, hyperparams, window)
    assert not np.array_equal(new_state.noise_key, state.noise_key)


def _window(obs, action, reward, discount=0.0):
    """A batch of one-step windows [B, 1, ...] ending in termination by default."""
    b = obs.shape[0]
    t = uniform.Transition(obs=obs[:, None], action=action[:, None],
                           reward=jnp.asarray(reward, jnp.float32)[:, None],
                           discount=jnp.full((b, 1), discount, jnp.float32),
                           next_obs=obs[:, None], action_prob=jnp.ones((b, 1)),
                           last=jnp.ones((b, 1), bool))
    return uniform.Window(t, jnp.zeros((b, 1), bool))


# ----- C51 ---------------------------------------------------------------------------------
ATOMS = jnp.array([0.0, 1.0, 2.0])


@pytest.mark.unit
@pytest.mark.parametrize("target_atoms, probs, expected", [
    # 0.5 -> half to 0 and to 1; 1.5 -> half to 1 and 2; 2.5 is clipped to 2
    ([0.5, 1.5, 2.5], [0.2, 0.3, 0.5], [0.1, 0.25, 0.65]),
    # every atom below v_min lands on v_min
    ([-3.0, -2.0, -1.0], [0.2, 0.3, 0.5], [1.0, 0.0, 0.0]),
    # discount 0 (a termination): every atom moves to r = 1.25
    ([1.25, 1.25, 1.25], [0.2, 0.3, 0.5], [0.0, 0.75, 0.25]),
    # atoms on the support stay
    ([0.0, 1.0, 2.0], [0.2, 0.3, 0.5], [0.2, 0.3, 0.5]),
])
def test_categorical_projection_by_hand(target_atoms, probs, expected):
    out = distributional.project(jnp.array(target_atoms), jnp.array(probs), ATOMS)
    np.testing.assert_allclose(out, expected, atol=1e-6)


FIVE = jnp.linspace(0.0, 4.0, 5)  # spacing 1
ROWS = jnp.array([[1.0, 0, 0, 0, 0], [0, 0, 0, 0, 1.0], [0, 1.0, 0, 0, 0]])  # s'_0, s'_1, s'_2


@pytest.mark.unit
def test_n_step_target_distribution_by_hand():
    r, gamma = jnp.array([1.0, 1.0, 1.0]), 0.5
    # whole window: R = 1 + 0.5 + 0.25 = 1.75, D = 0.125, bootstrap from s'_2 (mass at 1):
    # T z = 1.875 -> 0.125 at 1, 0.875 at 2
    out = distributional.n_step_target(r, jnp.full(3, gamma), ROWS,
                                       jnp.array([True, True, False]), FIVE)
    np.testing.assert_allclose(out, [0, 0.125, 0.875, 0, 0], atol=1e-6)
    # termination at step 1: R = 1.5, D = 0: T z = 1.5 for every atom
    out = distributional.n_step_target(r, jnp.array([gamma, 0.0, gamma]), ROWS,
                                       jnp.array([True, False, False]), FIVE)
    np.testing.assert_allclose(out, [0, 0.5, 0.5, 0, 0], atol=1e-6)
    # truncation at step 1: R = 1.5, D = 0.25, bootstrap from s'_1 (mass at 4): 2.5
    out = distributional.n_step_target(r, jnp.full(3, gamma), ROWS,
                                       jnp.array([True, False, False]), FIVE)
    np.testing.assert_allclose(out, [0, 0, 0.5, 0.5, 0], atol=1e-6)


@pytest.mark.unit
def test_c51_q_is_the_expectation_and_loss_is_the_cross_entropy():
    config = DQNConfig(hidden_sizes=(8,), distributional=True, num_atoms=3, v_min=0.0,
                       v_max=2.0, double_q=False, gamma=0.5)
    agent = DQN(config, 2)
    hyperparams = qlearn.agents.dqn.hyperparams(config)
    state = agent.init(jax.random.PRNGKey(0), jnp.zeros(3), hyperparams)
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, 3))
    logits = agent.outputs(state.params, obs)
    assert logits.shape == (4, 2, 3)
    q = jnp.sum(jax.nn.softmax(logits, -1) * ATOMS, -1)
    np.testing.assert_allclose(agent.q_values(state.params, obs, None, hyperparams), q,
                               rtol=1e-6)
    np.testing.assert_allclose(agent.greedy(state.params, obs, None, hyperparams)[1],
                               q.max(-1), rtol=1e-6)
    # terminal one-step windows with reward 1.5: target 0.5 at atom 1 and 0.5 at atom 2
    action = jnp.array([0, 1, 1, 0])
    loss, errors = agent.loss(state.params, state.target_params, hyperparams,
                              _window(obs, action, jnp.full(4, 1.5)))
    log_p = jax.nn.log_softmax(logits[jnp.arange(4), action], -1)
    expected = -(0.5 * log_p[:, 1] + 0.5 * log_p[:, 2])
    np.testing.assert_allclose(errors, expected, rtol=1e-5)
    assert float(loss) == pytest.approx(float(expected.mean()), rel=1e-5)


@pytest.mark.unit
def test_importance_weights_scale_the_loss():
    config = DQNConfig(hidden_sizes=(8,), loss="squared")
    agent = DQN(config, 2)
    hyperparams = qlearn.agents.dqn.hyperparams(config)
    state = agent.init(jax.random.PRNGKey(0), jnp.zeros(3), hyperparams)
    obs = jax.random.normal(jax.random.PRNGKey(1), (2, 3))
    window = _window(obs, jnp.array([0, 1]), jnp.array([1.0, -2.0]))
    _, td = agent.loss(state.params, state.target_params, hyperparams, window)
    weighted = dataclasses.replace(window, weights=jnp.array([1.0, 0.25]))
    loss, _ = agent.loss(state.params, state.target_params, hyperparams, weighted)
    expected = (0.5 * td[0] ** 2 + 0.25 * 0.5 * td[1] ** 2) / 2
    assert float(loss) == pytest.approx(float(expected), rel=1e-5)
    # new priorities are |delta|^alpha + eps
    _, _, priorities = agent.update_with_priorities(state, hyperparams, window)
    np.testing.assert_allclose(priorities, np.abs(td) ** 0.6 + 1e-6, rtol=1e-5)


@pytest.mark.unit
def test_importance_exponent_anneals_over_the_run():
    agent = DQN(DQNConfig(), 2, total_steps=1_000)
    hyperparams = qlearn.agents.dqn.hyperparams(agent.config)
    values = [float(agent.importance_exponent(hyperparams, s)) for s in (0, 500, 1_000, 5_000)]
    np.testing.assert_allclose(values, [0.4, 0.7, 1.0, 1.0], rtol=1e-6)


# ----- config ------------------------------------------------------------------------------
@pytest.mark.edge
@pytest.mark.parametrize("options, field", [
    (dict(distributional=True, multi_step_correction="retrace", n_step=3),
     "multi_step_correction"),
    (dict(num_atoms=1), "num_atoms"),
    (dict(v_min=1.0, v_max=1.0), "v_max"),
    (dict(priority_exponent=-0.5), "priority_exponent"),
    (dict(importance_exponent_end=1.5), "importance_exponent_end"),
    (dict(noisy_sigma0=0.0), "noisy_sigma0"),
    (dict(dueling=1), "dueling"),
])
def test_bad_rainbow_options_are_one_line_errors(options, field):
    with pytest.raises(ConfigError) as error:
        DQNConfig(**options).validate()
    assert error.value.field == field and "\n" not in str(error.value)


@pytest.mark.unit
def test_rainbow_flags():
    names = {f.name for f in dataclasses.fields(DQNConfig)}
    for field, spelled in [("dueling", "--dueling"), ("prioritized_replay", "--prioritized-replay"),
                           ("priority_exponent", "--priority-exponent"),
                           ("importance_exponent_start", "--importance-exponent-start"),
                           ("importance_exponent_end", "--importance-exponent-end"),
                           ("distributional", "--distributional"), ("num_atoms", "--num-atoms"),
                           ("noisy_nets", "--noisy-nets"), ("noisy_sigma0", "--noisy-sigma0")]:
        assert field in names and flag(field) == spelled
    # defaults leave DQN as it was
    assert not any(getattr(DQNConfig(), f) for f in
                   ("dueling", "prioritized_replay", "distributional", "noisy_nets"))


# ----- learning ----------------------------------------------------------------------------
GAMMA = 0.9
PROBE = DQNConfig(
    hidden_sizes=(32,), learning_rate=3e-3, gamma=GAMMA, batch_size=32, buffer_size=2_000,
    learning_starts=200, train_period=4, num_gradient_steps=1, target_update_period=40,
    loss="squared", epsilon_decay_steps=2_000, epsilon_end=0.2)


def _probe_q(config, env_id, obs, num_actions, total_steps=8_000):
    result = qlearn.train(config, env=env_id, seeds=1, total_steps=total_steps,
                          eval_period=total_steps, num_envs=4, num_eval_episodes=2,
                          num_heldout_states=8)
    params = jax.tree_util.tree_map(lambda x: x[0], result.params)
    agent = DQN(config, num_actions)
    return np.asarray(agent.q_values(params, jnp.asarray(obs, jnp.float32), None,
                                     qlearn.agents.dqn.hyperparams(config)))


@pytest.mark.learning
def test_c51_learns_two_step_discounting():
    config = dataclasses.replace(PROBE, distributional=True, num_atoms=21, v_min=-1.0,
                                 v_max=2.0, learning_rate=1e-3)
    q = _probe_q(config, "Probe-TwoStep", [[1.0, 0.0], [0.0, 1.0]], 1)
    np.testing.assert_allclose(q[:, 0], [GAMMA, 1.0], atol=0.05)


@pytest.mark.learning
def test_dueling_learns_reward_by_action():
    q = _probe_q(dataclasses.replace(PROBE, dueling=True), "Probe-RewardByAction", [[0.0]], 2)
    np.testing.assert_allclose(q[0], [-1.0, 1.0], atol=0.05)


ALL_PARTS = dict(dueling=True, prioritized_replay=True, distributional=True, noisy_nets=True,
                 n_step=3, epsilon_start=0.0, epsilon_end=0.0, num_atoms=51, v_min=0.0,
                 v_max=100.0, priority_exponent=0.5,
                 # the base this was measured on (500, 500 at 50k): the defaults before
                 # issue 15's sweep, without norm and with a constant step size
                 norm="none", learning_rate_decay=False, learning_rate=1e-2,
                 target_update_period=400)


@pytest.mark.edge
@pytest.mark.slow
def test_all_parts_vmapped_seeds_differ_and_resume_is_exact(tmp_path):
    config = DQNConfig(hidden_sizes=(16,), batch_size=16, buffer_size=1_024,
                       learning_starts=256, **ALL_PARTS)
    whole = assert_resume_is_exact(config, tmp_path, 512, env="CartPole-v1", seeds=2,
                                   num_envs=8, total_steps=1_536, eval_period=512,
                                   checkpoint_period=512, num_eval_episodes=2,
                                   num_heldout_states=8)
    kernels = np.asarray(whole.params["params"]["NoisyDense_0"]["mu_kernel"])
    assert not np.allclose(kernels[0], kernels[1])


@pytest.mark.learning
@pytest.mark.slow
def test_all_parts_learn_cartpole():
    # learning from 2,048 env steps, as the defaults did when this was measured
    config = DQNConfig(learning_starts=2_048, **ALL_PARTS)
    result = qlearn.train(config, env="CartPole-v1", seeds=2, total_steps=50_000,
                          eval_period=10_000, num_eval_episodes=10)
    final = [row["eval_return_mean"] for row in result.metrics if row["step"] >= 50_000]
    assert min(final) >= 150, final


@pytest.mark.unit
@pytest.mark.parametrize("name", ["rainbow", "rainbow-minatar"])
def test_rainbow_presets_turn_every_part_on_and_validate(name):
    from qlearn import presets

    agent_options, _ = presets.resolve(name, {}, {})
    config = DQNConfig(**agent_options)
    config.validate()
    assert config.n_step == 3 and config.num_atoms == 51 and config.priority_exponent == 0.5
    assert config.dueling and config.prioritized_replay and config.distributional
    assert config.noisy_nets and config.double_q and config.noisy_sigma0 == 0.5
    assert config.epsilon_start == config.epsilon_end == 0.0
    if name == "rainbow":  # Hessel et al. (2018), Table 1, in agent steps
        assert (config.learning_rate, config.adam_eps) == (6.25e-5, 1.5e-4)
        assert (config.v_min, config.v_max) == (-10.0, 10.0)
        assert (config.importance_exponent_start, config.importance_exponent_end) == (0.4, 1.0)
        assert config.target_update_period == 8_000 and config.learning_starts == 20_000


@pytest.mark.edge
@pytest.mark.slow
def test_host_loop_learns_with_every_part_and_reprioritises():
    from qlearn.loops import host
    from qlearn.loops.train_config import TrainConfig

    config = DQNConfig(hidden_sizes=(16,), batch_size=16, buffer_size=512, learning_starts=64,
                       train_period=4, **ALL_PARTS)
    run = TrainConfig(env="CartPole-v1", loop="host", num_envs=4, total_steps=192,
                      eval_period=192, num_eval_episodes=1, num_heldout_states=8)
    trainer = host.make_trainer(config, run)
    try:
        state, history = trainer.run()
    finally:
        trainer.close()
    assert bool(history[-1]["finite"][0])
    leaves = np.asarray(state.buffer.tree.leaves())[:192]
    # windows whose last steps are written hold a priority; updated ones differ from 1
    assert (leaves > 0).sum() == 192 - 2 * 4 and len(np.unique(leaves[leaves > 0])) > 1


@pytest.mark.edge
def test_apex_takes_every_rainbow_part():
    # Ape-X's shards are prioritised too (tests/test_apex_priorities.py); every part
    # of Rainbow passes its checks there.
    from qlearn.distributed.apex import ApexConfig
    from qlearn.loops.train_config import TrainConfig

    ApexConfig().validate(qlearn.DQNConfig(**{**qlearn.presets.PRESETS["rainbow"]["agent"],
                                              "buffer_size": 20_000}), TrainConfig())
