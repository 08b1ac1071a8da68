"""Tier 1: hand-computed TD targets, losses, exploration probabilities and schedules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qlearn.core import exploration, losses, schedules, targets

pytestmark = pytest.mark.unit

Q_T = jnp.array([1.0, 3.0, 2.0])


def test_q_learning_target():
    # 0.5 + 0.9 * max(1, 3, 2) = 3.2
    assert targets.q_learning_target(0.5, 0.9, Q_T) == pytest.approx(3.2)
    # termination: discount 0 leaves the reward alone
    assert targets.q_learning_target(0.5, 0.0, Q_T) == pytest.approx(0.5)


def test_sarsa_target_uses_the_given_next_action():
    # 0.5 + 0.9 * q_t[2] = 0.5 + 1.8 = 2.3
    assert targets.sarsa_target(0.5, 0.9, Q_T, 2) == pytest.approx(2.3)
    assert targets.sarsa_target(0.5, 0.9, Q_T, 0) == pytest.approx(1.4)


def test_expected_sarsa_target():
    probs = jnp.array([0.2, 0.5, 0.3])
    # E[q] = 0.2 + 1.5 + 0.6 = 2.3; 1 + 0.5 * 2.3 = 2.15
    assert targets.expected_sarsa_target(1.0, 0.5, Q_T, probs) == pytest.approx(2.15)


def test_double_q_learning_selects_with_one_and_evaluates_with_the_other():
    selector = jnp.array([0.0, 0.0, 5.0])  # argmax 2
    value = jnp.array([10.0, 20.0, -1.0])
    # 1 + 0.9 * value[2] = 1 - 0.9 = 0.1, not 1 + 0.9 * 20
    assert targets.double_q_learning_target(1.0, 0.9, value, selector) == pytest.approx(0.1)


def test_td_error_and_stopped_gradient():
    q_tm1 = jnp.array([2.0, 4.0])

    def loss(q):
        y = targets.q_learning_target(1.0, 0.5, q)  # target built from the same values
        return targets.td_error(q, 1, y)

    assert loss(q_tm1) == pytest.approx(1.0 + 0.5 * 4.0 - 4.0)
    # d/dq of (y - q[1]) with y stopped is -e_1
    np.testing.assert_allclose(jax.grad(loss)(q_tm1), [0.0, -1.0])


def test_targets_vmap_over_a_batch():
    r = jnp.array([0.0, 1.0])
    d = jnp.array([0.9, 0.0])
    q = jnp.array([[1.0, 2.0], [5.0, 6.0]])
    np.testing.assert_allclose(jax.vmap(targets.q_learning_target)(r, d, q), [1.8, 1.0])


def test_losses_by_hand():
    x = jnp.array([0.5, -2.0, 3.0])
    np.testing.assert_allclose(losses.squared_loss(x), [0.125, 2.0, 4.5])
    # huber delta 1: 0.5*0.25, 1*(2-0.5), 1*(3-0.5)
    np.testing.assert_allclose(losses.huber_loss(x), [0.125, 1.5, 2.5])
    assert losses.td_loss(x, "squared") == pytest.approx((0.125 + 2.0 + 4.5) / 3)
    assert losses.td_loss(x, "huber") == pytest.approx((0.125 + 1.5 + 2.5) / 3)
    w = jnp.array([2.0, 0.0, 1.0])
    assert losses.td_loss(x, "huber", w) == pytest.approx((0.25 + 0.0 + 2.5) / 3)
    with pytest.raises(ValueError):
        losses.td_loss(x, "absolute")


def test_huber_gradient_is_clipped():
    g = jax.grad(lambda x: losses.huber_loss(x))
    assert g(0.3) == pytest.approx(0.3)
    assert g(5.0) == pytest.approx(1.0)
    assert g(-5.0) == pytest.approx(-1.0)


def test_epsilon_greedy_never_draws_the_greedy_action_at_random():
    q = jnp.array([0.0, 2.0, 1.0, -1.0])
    probs = exploration.epsilon_greedy_probs(q, 0.3)
    np.testing.assert_allclose(probs, [0.1, 0.7, 0.1, 0.1], rtol=1e-6)
    np.testing.assert_allclose(exploration.epsilon_greedy_probs(q, 1.0), [1 / 3, 0, 1 / 3, 1 / 3],
                               rtol=1e-6)
    np.testing.assert_allclose(exploration.epsilon_greedy_probs(q, 0.0), [0, 1, 0, 0])
    # a single action takes all the probability whatever epsilon is
    np.testing.assert_allclose(exploration.epsilon_greedy_probs(jnp.array([3.0]), 0.5), [1.0])


def test_epsilon_greedy_mixture_can_draw_the_greedy_action():
    q = jnp.array([0.0, 2.0, 1.0, -1.0])
    probs = exploration.epsilon_greedy_mixture_probs(q, 0.4)
    np.testing.assert_allclose(probs, [0.1, 0.7, 0.1, 0.1], rtol=1e-6)


@pytest.mark.parametrize("num_actions", [2, 3, 4, 18])
def test_the_two_epsilon_greedy_forms_agree_at_rescaled_epsilons(num_actions):
    # epsilon_greedy(eps) = epsilon_greedy_mixture(eps |A| / (|A| - 1)), and back.
    q = jax.random.normal(jax.random.PRNGKey(num_actions), (num_actions,))
    for eps in np.linspace(0.0, (num_actions - 1) / num_actions, 7):
        ours = exploration.epsilon_greedy_probs(q, eps)
        papers = exploration.epsilon_greedy_mixture_probs(q, eps * num_actions / (num_actions - 1))
        np.testing.assert_allclose(ours, papers, rtol=1e-6, atol=1e-7)
    for eps in np.linspace(0.0, 1.0, 7):
        papers = exploration.epsilon_greedy_mixture_probs(q, eps)
        ours = exploration.epsilon_greedy_probs(q, eps * (num_actions - 1) / num_actions)
        np.testing.assert_allclose(ours, papers, rtol=1e-6, atol=1e-7)


def test_a_papers_epsilon_explores_more_under_qlearns_form():
    # |A| = 4, eps = 0.1: greedy 0.9 here, 1 - 0.1 + 0.1 / 4 = 0.925 in the mixture form.
    q = jnp.array([0.0, 2.0, 1.0, -1.0])
    np.testing.assert_allclose(exploration.epsilon_greedy_probs(q, 0.1)[1], 0.9, rtol=1e-6)
    np.testing.assert_allclose(exploration.epsilon_greedy_mixture_probs(q, 0.1)[1], 0.925,
                               rtol=1e-6)
    np.testing.assert_allclose(exploration.epsilon_greedy_probs(q, 0.075),
                               [0.025, 0.925, 0.025, 0.025], rtol=1e-6)


def test_ties_go_to_the_lowest_index():
    np.testing.assert_allclose(exploration.epsilon_greedy_probs(jnp.array([1.0, 1.0]), 0.2),
                               [0.8, 0.2])


def test_boltzmann_probabilities():
    q = jnp.array([0.0, jnp.log(3.0)])
    # T = 1: exp(0) : exp(log 3) = 1 : 3
    np.testing.assert_allclose(exploration.boltzmann_probs(q, 1.0), [0.25, 0.75], rtol=1e-6)
    # T = 0.5 doubles the logits: 1 : 9
    np.testing.assert_allclose(exploration.boltzmann_probs(q, 0.5), [0.1, 0.9], rtol=1e-6)


def test_sample_action_returns_the_probability_of_the_action_taken():
    probs = jnp.array([0.1, 0.7, 0.2])
    keys = jax.random.split(jax.random.PRNGKey(0), 20_000)
    actions, taken = jax.vmap(exploration.sample_action, in_axes=(0, None))(keys, probs)
    np.testing.assert_allclose(taken, probs[actions])
    freq = np.bincount(np.asarray(actions), minlength=3) / len(keys)
    np.testing.assert_allclose(freq, probs, atol=0.015)


@pytest.mark.parametrize("probs", [[0.1, 0.7, 0.2], [0.0, 1.0, 0.0], [0.5, 0.5], [0.25] * 4])
def test_sample_action_draws_what_jax_random_choice_draws_without_a_loop(probs):
    # The same inverse-CDF draw as jax.random.choice (so runs keep their bits), with the
    # search compiled as one comparison rather than searchsorted's loop.
    import qlearn.core.seeding  # noqa: F401  (straight-line threefry, so no loop is left)

    probs = jnp.array(probs)
    keys = jax.random.split(jax.random.PRNGKey(1), 5_000)
    ours, _ = jax.vmap(exploration.sample_action, in_axes=(0, None))(keys, probs)
    theirs = jax.vmap(lambda k: jax.random.choice(k, probs.shape[-1], p=probs))(keys)
    np.testing.assert_array_equal(ours, theirs)
    hlo = jax.jit(exploration.sample_action).lower(keys[0], probs).compile().as_text()
    assert " while(" not in hlo


def test_schedules_by_hand():
    lin = schedules.linear(1.0, 0.1, 100)
    assert float(lin(0)) == pytest.approx(1.0)
    assert float(lin(50)) == pytest.approx(0.55)
    assert float(lin(100)) == pytest.approx(0.1)
    assert float(lin(1000)) == pytest.approx(0.1)
    exp = schedules.exponential(1.0, 0.01, 100)
    assert float(exp(50)) == pytest.approx(0.1, rel=1e-5)
    assert float(exp(100)) == pytest.approx(0.01, rel=1e-5)
    assert float(exp(500)) == pytest.approx(0.01, rel=1e-5)
    assert float(schedules.constant(0.3)(12345)) == pytest.approx(0.3)


def test_schedule_values_can_be_traced():
    f = jax.jit(lambda start, step: schedules.linear(start, 0.0, 10)(step))
    assert float(f(jnp.float32(2.0), 5)) == pytest.approx(1.0)
    assert float(f(jnp.float32(4.0), 5)) == pytest.approx(2.0)


def test_threefry_compiles_straight_line_on_cpu_with_the_same_bits():
    # qlearn.core.seeding registers JAX's straight-line threefry lowering for the CPU:
    # no while loop per random draw, and the Random123 known-answer vector unchanged.
    from jax.extend.random import threefry_2x32

    from qlearn.core import seeding

    assert seeding.STRAIGHT_LINE_THREEFRY, "JAX's threefry lowering rule has moved"
    hlo = jax.jit(lambda k: jax.random.uniform(k, (5,))).lower(
        jax.random.PRNGKey(3)).compile().as_text()
    assert " while(" not in hlo
    bits = jax.jit(threefry_2x32)(np.uint32([0x13198A2E, 0x03707344]),
                                  np.uint32([0x243F6A88, 0x85A308D3]))
    assert [int(b) for b in bits] == [0xC4923A9C, 0x483DF7A0]
