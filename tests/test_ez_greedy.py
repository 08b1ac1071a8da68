"""epsilon-z-greedy (temporally extended exploration): the step rule, the duration
distribution, the loop's carried options, and the configs that refuse it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qlearn
from qlearn.agents.configs import DQNConfig
from qlearn.core import exploration
from qlearn.errors import ConfigError
from qlearn.loops import jax_native
from qlearn.loops.train_config import TrainConfig

Q = jnp.array([0.0, 2.0, 1.0])  # greedy action 1


def _steps(keys, held, left, epsilon, exponent=2.0, max_duration=5):
    return jax.vmap(exploration.ez_greedy_step, in_axes=(0, None, None, None, None, None,
                                                         None))(
        keys, Q, jnp.int32(held), jnp.int32(left), jnp.float32(epsilon),
        jnp.float32(exponent), max_duration)


@pytest.mark.unit
def test_a_running_option_repeats_its_action_with_probability_one():
    actions, probs, left = _steps(jax.random.split(jax.random.PRNGKey(0), 200), 2, 3, 1.0)
    np.testing.assert_array_equal(actions, 2)
    np.testing.assert_array_equal(probs, 1.0)
    np.testing.assert_array_equal(left, 2)


@pytest.mark.unit
def test_without_an_option_epsilon_zero_is_greedy_and_starts_none():
    actions, probs, left = _steps(jax.random.split(jax.random.PRNGKey(1), 200), 0, 0, 0.0)
    np.testing.assert_array_equal(actions, 1)
    np.testing.assert_array_equal(probs, 1.0)
    np.testing.assert_array_equal(left, 0)


@pytest.mark.unit
def test_epsilon_one_starts_an_option_with_a_uniform_action_and_zeta_duration():
    n = 40_000
    actions, probs, left = _steps(jax.random.split(jax.random.PRNGKey(2), n), 0, 0, 1.0)
    counts = np.bincount(np.asarray(actions), minlength=3) / n
    np.testing.assert_allclose(counts, 1 / 3, atol=0.01)
    np.testing.assert_allclose(probs, 1 / 3, rtol=1e-6)  # mixture form at eps 1
    # duration n = left + 1 in 1..5 with P(n) = n^-2 / sum_k k^-2
    weights = 1.0 / np.arange(1, 6) ** 2
    expected = weights / weights.sum()
    found = np.bincount(np.asarray(left) + 1, minlength=6)[1:] / n
    np.testing.assert_allclose(found, expected, atol=0.01)


@pytest.mark.unit
def test_the_probability_of_a_fresh_choice_is_the_mixture_epsilon_greedys():
    actions, probs, left = _steps(jax.random.split(jax.random.PRNGKey(3), 2000), 0, 0, 0.3)
    expected = np.asarray(exploration.epsilon_greedy_mixture_probs(Q, 0.3))[np.asarray(actions)]
    np.testing.assert_allclose(probs, expected, rtol=1e-6)
    greedy = np.asarray(actions) == 1
    assert 0.7 < greedy.mean() < 0.9  # 1 - 0.3 + 0.1 = 0.8
    # an option that holds beyond this step starts w.p. 0.3 (1 - P(n = 1)), P(1) = 1 / H
    held_on = 0.3 * (1 - 1 / np.sum(1.0 / np.arange(1, 6) ** 2))
    assert abs(np.mean(np.asarray(left) > 0) - held_on) < 0.03


@pytest.mark.edge
def test_a_one_step_maximum_never_holds_an_option():
    _, _, left = _steps(jax.random.split(jax.random.PRNGKey(4), 500), 0, 0, 1.0,
                        max_duration=1)
    np.testing.assert_array_equal(left, 0)


def _trainer():
    config = DQNConfig(exploration="ez_greedy", epsilon_start=1.0, epsilon_end=1.0,
                       epsilon_schedule="constant", ez_max_duration=50, learning_starts=10**6)
    run = TrainConfig(env="CartPole-v1", num_envs=4, total_steps=4_000, eval_period=4_000,
                      num_eval_episodes=2)
    jax_native.validate(config, run)
    return jax_native.JaxNativeTrainer(config, run)


@pytest.mark.edge
def test_the_loop_carries_options_across_steps_and_drops_them_at_episode_ends():
    trainer = _trainer()
    state = trainer.init(jax.random.PRNGKey(5))
    step = jax.jit(lambda s: trainer.env_step(trainer.hyperparams, s))
    ended = carried = 0
    for _ in range(60):
        before = state.option
        state, transition = step(state)
        held = np.asarray(before[1]) > 0
        # a running option took its held action again, with probability 1
        np.testing.assert_array_equal(np.asarray(transition.action)[held],
                                      np.asarray(before[0])[held])
        np.testing.assert_array_equal(np.asarray(transition.action_prob)[held], 1.0)
        last = np.asarray(transition.last)
        going = held & ~last
        np.testing.assert_array_equal(np.asarray(state.option[1])[going],
                                      np.asarray(before[1])[going] - 1)
        # the option ends with its episode
        np.testing.assert_array_equal(np.asarray(state.option[1])[last], 0)
        ended += int(last.sum())
        carried += int(going.sum())
    assert ended > 0 and carried > 0  # both cases were seen


@pytest.mark.edge
@pytest.mark.parametrize("agent, train, field", [
    (dict(multi_step_correction="retrace", n_step=3), {}, "multi_step_correction"),
    (dict(ez_exponent=1.0), {}, "ez_exponent"),
    (dict(ez_max_duration=0), {}, "ez_max_duration"),
    ({}, dict(loop="host"), "exploration"),
])
def test_bad_ez_greedy_settings_are_one_line_config_errors(agent, train, field):
    config = DQNConfig(exploration="ez_greedy", **agent)
    with pytest.raises(ConfigError, match=field):
        qlearn.train(config, env="CartPole-v1", total_steps=2_000, **train)


@pytest.mark.edge
def test_an_ez_greedy_run_resumes_exactly_with_its_options(tmp_path):
    # interrupted after the evaluation at 512 env steps, mid-options (epsilon near 1)
    from conftest import assert_resume_is_exact

    config = DQNConfig(hidden_sizes=(16,), batch_size=16, buffer_size=1_024,
                       learning_starts=256, exploration="ez_greedy", ez_max_duration=30)
    assert_resume_is_exact(config, tmp_path, 512, env="CartPole-v1", seeds=2, num_envs=8,
                           total_steps=1_536, eval_period=512, checkpoint_period=512,
                           num_eval_episodes=2, num_heldout_states=8)
