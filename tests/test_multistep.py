"""Multi-step returns and off-policy corrections: hand-computed targets, edge cases,
identities, the stored behaviour probabilities, and learning on a probe whose
uncorrected n-step target is provably wrong (replay's n-step windows:
tests/test_replay_windows.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import qlearn
from qlearn.agents.dqn import DQN, DQNConfig, hyperparams
from qlearn.core import exploration, multistep
from qlearn.loops.jax_native import TrainConfig, make_trainer, seed_keys
from qlearn.replay import uniform

# A window of three steps, gamma 0.9, two actions (numbers used by every hand computation).
R = jnp.array([1.0, 2.0, 3.0])
DISCOUNT = jnp.full(3, 0.9)
Q_NEXT = jnp.array([[1.0, 4.0], [2.0, 0.0], [5.0, 3.0]])  # Q(s'_k, .)
ACTIONS_NEXT = jnp.array([1, 1, 0])  # a_1 = 1 at s'_0 (greedy), a_2 = 1 at s'_1 (not greedy)
MU_NEXT = jnp.array([0.8, 0.25, 1.0])
CONTINUES = jnp.array([True, True, False])
GREEDY_PI = jax.vmap(exploration.greedy_probs)(Q_NEXT)  # v = [4, 2, 5]
STOCHASTIC_PI = jnp.array([[0.2, 0.8], [0.6, 0.4], [0.5, 0.5]])  # v = [3.4, 1.2, 4]


def _target(correction, pi=GREEDY_PI, lam=0.5, discount=DISCOUNT, continues=CONTINUES,
            r=R, max_ratio=jnp.inf):
    return float(multistep.corrected_return(correction, r, discount, Q_NEXT, pi, ACTIONS_NEXT,
                                            MU_NEXT, continues, lam, max_ratio))


# ----- tier 1: every variant by hand ---------------------------------------------------
@pytest.mark.unit
def test_uncorrected_n_step_return():
    # 1 + 0.9 * 2 + 0.81 * 3 + 0.729 * max(5, 3)
    assert _target("none") == pytest.approx(1 + 1.8 + 2.43 + 3.645)


@pytest.mark.unit
def test_peng_q_lambda():
    # G_2 = 3 + 0.9 * 5 = 7.5; G_1 = 2 + 0.9 (0.5 * 2 + 0.5 * 7.5) = 6.275;
    # G_0 = 1 + 0.9 (0.5 * 4 + 0.5 * 6.275) = 5.62375
    assert _target("peng_q_lambda") == pytest.approx(5.62375)


@pytest.mark.unit
def test_n_step_and_lambda_return_helpers():
    v = jnp.max(Q_NEXT, axis=-1)
    assert float(multistep.n_step_return(R, DISCOUNT, v, CONTINUES)) == pytest.approx(8.875)
    assert float(multistep.lambda_return(R, DISCOUNT, v, 0.5, CONTINUES)) == pytest.approx(
        5.62375)


@pytest.mark.parametrize("correction", ["watkins_q_lambda", "tree_backup", "retrace"])
@pytest.mark.unit
def test_greedy_target_cuts_the_trace_at_the_first_exploratory_action(correction):
    # c_0 = 0.5 (a_1 greedy), c_1 = 0 (a_2 not greedy): G_1 = 2 + 0.9 * 2 = 3.8;
    # G_0 = 1 + 0.9 (4 + 0.5 (3.8 - Q(s'_0, a_1) = 4)) = 4.51.
    # With a greedy pi, pi/mu = 1/mu >= 1 for the greedy action, so retrace's
    # min(1, pi/mu) = pi: retrace = tree_backup = watkins_q_lambda for ANY mu.
    assert _target(correction) == pytest.approx(4.51)


@pytest.mark.unit
def test_importance_sampling_greedy_target():
    # c_0 = 0.5 / 0.8 = 0.625, c_1 = 0: G_0 = 1 + 0.9 (4 + 0.625 (3.8 - 4)) = 4.4875
    assert _target("importance_sampling") == pytest.approx(4.4875)


@pytest.mark.unit
def test_stochastic_target_policy_separates_the_corrections():
    # v = [3.4, 1.2, 4]; baselines Q(s'_0, a_1) = 4, Q(s'_1, a_2) = 0; G_2 = 3 + 0.9*4 = 6.6.
    # tree backup: c = 0.5 * [0.8, 0.4]: G_1 = 2 + 0.9 (1.2 + 0.2 * 6.6) = 4.268,
    #   G_0 = 1 + 0.9 (3.4 + 0.4 (4.268 - 4)) = 4.15648
    assert _target("tree_backup", STOCHASTIC_PI) == pytest.approx(4.15648)
    # retrace: c = 0.5 * min(1, [0.8/0.8, 0.4/0.25]) = [0.5, 0.5]: G_1 = 6.05, G_0 = 4.9825
    assert _target("retrace", STOCHASTIC_PI) == pytest.approx(4.9825)
    # importance sampling: c = 0.5 * [1, 1.6]: G_1 = 2 + 0.9 (1.2 + 0.8 * 6.6) = 7.832,
    #   G_0 = 1 + 0.9 (3.4 + 0.5 * 3.832) = 5.7844
    assert _target("importance_sampling", STOCHASTIC_PI) == pytest.approx(5.7844)
    # truncated at 1.2: c_1 = 0.6: G_1 = 6.644, G_0 = 1 + 0.9 (3.4 + 0.5 * 2.644) = 5.2498
    assert _target("importance_sampling", STOCHASTIC_PI, max_ratio=1.2) == pytest.approx(5.2498)
    # watkins cuts where a is not pi's most likely action (a_2 = 1 at s'_1, argmax 0):
    # G_1 = 2 + 0.9 * 1.2 = 3.08; G_0 = 1 + 0.9 (3.4 + 0.5 (3.08 - 4)) = 3.646
    assert _target("watkins_q_lambda", STOCHASTIC_PI) == pytest.approx(3.646)


@pytest.mark.unit
def test_peng_q_lambda_bootstraps_from_the_target_policys_expected_value():
    # pi epsilon-greedy (qlearn's form) with eps 0.5 over Q(s') = [1, 0]: greedy 1 - 0.5,
    # the other action 0.5 / (2 - 1), so v = 0.5 * 1 + 0.5 * 0 = 0.5, not max Q = 1.
    q = jnp.array([[1.0, 0.0]])
    pi = jax.vmap(exploration.epsilon_greedy_probs, in_axes=(0, None))(q, 0.5)
    np.testing.assert_allclose(pi, [[0.5, 0.5]])
    target = multistep.corrected_return("peng_q_lambda", jnp.array([1.0]), jnp.array([0.9]), q,
                                        pi, jnp.array([0]), jnp.array([1.0]),
                                        jnp.array([False]), 0.5)
    assert float(target) == pytest.approx(1 + 0.9 * 0.5)  # 1.45; a max-bootstrap gives 1.9
    # two steps, lambda 0.5, Q(s'_1) = [0, 2] (v_1 = 1): G_1 = 1 + 0.9 * 1 = 1.9,
    # G_0 = 1 + 0.9 (0.5 * 0.5 + 0.5 * 1.9) = 2.08 (max-bootstrap: 1 + 0.9 (0.5 + 1.4) = 2.71)
    q = jnp.array([[1.0, 0.0], [0.0, 2.0]])
    pi = jax.vmap(exploration.epsilon_greedy_probs, in_axes=(0, None))(q, 0.5)
    target = multistep.corrected_return("peng_q_lambda", jnp.ones(2), jnp.full(2, 0.9), q, pi,
                                        jnp.array([1, 0]), jnp.array([0.5, 1.0]),
                                        jnp.array([True, False]), 0.5)
    assert float(target) == pytest.approx(2.08)
    # with a greedy pi, v is max Q: Peng & Williams's own target
    greedy = jax.vmap(exploration.greedy_probs)(q)
    target = multistep.corrected_return("peng_q_lambda", jnp.ones(2), jnp.full(2, 0.9), q,
                                        greedy, jnp.array([1, 0]), jnp.array([0.5, 1.0]),
                                        jnp.array([True, False]), 0.5)
    assert float(target) == pytest.approx(2.71)


@pytest.mark.unit
def test_lambda_one_gives_the_textbook_control_variate_and_tree_backup_returns():
    # STOCHASTIC_PI: v = [3.4, 1.2, 4], Q(s'_0, a_1) = 4, Q(s'_1, a_2) = 0, G_2 = 6.6;
    # rho_1 = 0.8 / 0.8 = 1, rho_2 = 0.4 / 0.25 = 1.6.
    # Sutton & Barto 2nd ed. eq. 7.14, G = R + gamma (rho G' + V(S') - rho Q(S', A')):
    #   G_1 = 2 + 0.9 (1.6 * 6.6 + 1.2 - 1.6 * 0) = 12.584,
    #   G_0 = 1 + 0.9 (1 * 12.584 + 3.4 - 1 * 4) = 11.7856
    assert _target("importance_sampling", STOCHASTIC_PI, lam=1.0) == pytest.approx(11.7856)
    # (the plain per-decision estimator G = R + gamma rho G', ending on v, gives
    #  G_1 = 2 + 0.9 * 1.6 * 6.6 = 11.504, G_0 = 1 + 0.9 * 11.504 = 11.3536: not this one)
    assert _target("importance_sampling", STOCHASTIC_PI, lam=1.0) != pytest.approx(11.3536)
    # n-step tree backup, G = R + gamma (sum_{a != A'} pi(a) Q(S', a) + pi(A') G'):
    #   G_1 = 2 + 0.9 (0.6 * 2 + 0.4 * 6.6) = 5.456, G_0 = 1 + 0.9 (0.2 * 1 + 0.8 * 5.456)
    assert _target("tree_backup", STOCHASTIC_PI, lam=1.0) == pytest.approx(5.10832)


@pytest.mark.unit
def test_watkins_counts_only_the_lowest_index_maximiser_as_greedy():
    # Q(s'_0) = [3, 3] ties; the greedy target policy picks action 0 (lowest index).
    q = jnp.array([[3.0, 3.0], [1.0, 2.0]])
    pi = jax.vmap(exploration.greedy_probs)(q)
    np.testing.assert_allclose(pi, [[1.0, 0.0], [0.0, 1.0]])
    r, discount, continues, mu = jnp.ones(2), jnp.full(2, 0.9), jnp.array([True, False]), \
        jnp.array([0.5, 1.0])

    def target(correction, a_1):
        return float(multistep.corrected_return(correction, r, discount, q, pi,
                                                jnp.array([a_1, 0]), mu, continues, 0.5))

    # a_1 = 0, the lowest-index maximiser: the trace goes on.
    # G_1 = 1 + 0.9 * 2 = 2.8; G_0 = 1 + 0.9 (3 + 0.5 (2.8 - 3)) = 3.61
    assert target("watkins_q_lambda", 0) == pytest.approx(3.61)
    # a_1 = 1 ties for the max but is not pi's action: the trace is cut, G_0 = 1 + 0.9 * 3.
    # (Sutton & Barto 1998, 7.6, would count it greedy and give 3.61 here too.)
    assert target("watkins_q_lambda", 1) == pytest.approx(3.7)
    # the cut follows pi, so tree backup and retrace (c = 0 where pi is 0) agree on ties
    for correction in ("tree_backup", "retrace"):
        assert target(correction, 0) == pytest.approx(3.61)
        assert target(correction, 1) == pytest.approx(3.7)


@pytest.mark.parametrize("correction", multistep.CORRECTIONS)
@pytest.mark.edge
def test_termination_inside_the_window_stops_accumulation(correction):
    # step 1 terminates (discount 0, the window does not continue past it); step 2 is
    # another episode's data and is poisoned with NaN to prove it is never read.
    r = R.at[2].set(jnp.nan)
    target = _target(correction, r=r, discount=DISCOUNT.at[1].set(0.0),
                     continues=jnp.array([True, False, False]))
    if correction == "none":
        expected = 1 + 0.9 * 2  # no bootstrap after the termination
    elif correction == "peng_q_lambda":
        expected = 1 + 0.9 * (0.5 * 4 + 0.5 * 2)
    elif correction == "importance_sampling":
        expected = 1 + 0.9 * (4 + 0.625 * (2 - 4))
    else:
        expected = 1 + 0.9 * (4 + 0.5 * (2 - 4))
    assert target == pytest.approx(expected)


@pytest.mark.parametrize("correction", multistep.CORRECTIONS)
@pytest.mark.edge
def test_truncation_inside_the_window_bootstraps_from_the_final_observation(correction):
    # step 1 is truncated: discount stays 0.9, the window stops, G_1 = 2 + 0.9 * v_1 = 3.8.
    r = R.at[2].set(jnp.nan)
    target = _target(correction, r=r, continues=jnp.array([True, False, False]))
    g_1 = 2 + 0.9 * 2
    expected = {"none": 1 + 0.9 * g_1, "peng_q_lambda": 1 + 0.9 * (0.5 * 4 + 0.5 * g_1),
                "importance_sampling": 1 + 0.9 * (4 + 0.625 * (g_1 - 4))}.get(
                    correction, 1 + 0.9 * (4 + 0.5 * (g_1 - 4)))
    assert target == pytest.approx(expected)


# ----- tier 2: reductions and identities ----------------------------------------------
@pytest.mark.parametrize("correction", multistep.CORRECTIONS)
@pytest.mark.edge
def test_n_equal_one_is_the_one_step_target(correction):
    one = slice(0, 1)
    target = multistep.corrected_return(correction, R[one], DISCOUNT[one], Q_NEXT[one],
                                        STOCHASTIC_PI[one], ACTIONS_NEXT[one], MU_NEXT[one],
                                        jnp.array([True]), 0.5)
    # continues is forced False at the last step: 1 + 0.9 * (0.2 * 1 + 0.8 * 4)
    assert float(target) == pytest.approx(1 + 0.9 * 3.4)


@pytest.mark.parametrize("correction", [c for c in multistep.CORRECTIONS if c != "none"])
@pytest.mark.edge
def test_lambda_zero_is_the_one_step_target(correction):
    assert _target(correction, STOCHASTIC_PI, lam=0.0) == pytest.approx(1 + 0.9 * 3.4)


@pytest.mark.edge
def test_lambda_one_edge_cases():
    # Peng's Q(lambda = 1) is the uncorrected n-step return.
    assert _target("peng_q_lambda", lam=1.0) == pytest.approx(_target("none"))
    # With lambda = 1 and every action greedy, watkins does not cut: also the n-step return.
    all_greedy = jnp.array([1, 0, 0])
    watkins = multistep.corrected_return("watkins_q_lambda", R, DISCOUNT, Q_NEXT, GREEDY_PI,
                                         all_greedy, MU_NEXT, CONTINUES, 1.0)
    assert float(watkins) == pytest.approx(_target("none"))


windows = st.integers(1, 5).flatmap(lambda n: st.tuples(
    st.lists(st.floats(-5, 5), min_size=n, max_size=n),
    st.lists(st.lists(st.floats(-5, 5), min_size=3, max_size=3), min_size=n, max_size=n),
    st.lists(st.integers(0, 2), min_size=n, max_size=n),
    st.lists(st.floats(0.05, 1.0), min_size=n, max_size=n),
    st.lists(st.booleans(), min_size=n, max_size=n),
    st.floats(0.0, 1.0)))


def _random_window(data):
    rewards, q, actions, probs, continues, lam = data
    q = jnp.asarray(q, jnp.float32)
    n = q.shape[0]
    return (jnp.asarray(rewards, jnp.float32), jnp.full(n, 0.95), q,
            jnp.asarray(actions), jnp.asarray(continues), lam, jnp.asarray(probs, jnp.float32))


@settings(max_examples=40, deadline=None)
@given(windows)
@pytest.mark.unit
def test_on_policy_data_gives_unit_importance_weights(data):
    r, discount, q, actions, continues, lam, probs = _random_window(data)
    pi = jax.nn.softmax(q)
    pi_taken = jnp.take_along_axis(pi, actions[:, None], axis=-1)[:, 0]
    # mu = pi: every ratio is 1, so importance sampling's and retrace's traces are both
    # lambda and their returns agree.
    weights = multistep.trace_coefficients("importance_sampling", 1.0, pi_taken, pi_taken,
                                           actions == 0)
    np.testing.assert_allclose(weights, 1.0, rtol=1e-6)
    is_return = multistep.corrected_return("importance_sampling", r, discount, q, pi, actions,
                                           pi_taken, continues, lam)
    retrace = multistep.corrected_return("retrace", r, discount, q, pi, actions, pi_taken,
                                         continues, lam)
    assert float(is_return) == pytest.approx(float(retrace), rel=1e-5, abs=1e-5)


@settings(max_examples=40, deadline=None)
@given(windows)
@pytest.mark.unit
def test_retrace_equals_importance_sampling_when_every_ratio_is_at_most_one(data):
    r, discount, q, actions, continues, lam, probs = _random_window(data)
    pi = jax.nn.softmax(q)
    pi_taken = jnp.take_along_axis(pi, actions[:, None], axis=-1)[:, 0]
    mu = jnp.maximum(pi_taken, probs)  # mu >= pi for every action taken: pi/mu <= 1
    a = multistep.corrected_return("importance_sampling", r, discount, q, pi, actions, mu,
                                   continues, lam)
    b = multistep.corrected_return("retrace", r, discount, q, pi, actions, mu, continues, lam)
    assert float(a) == pytest.approx(float(b), rel=1e-5, abs=1e-5)


@settings(max_examples=40, deadline=None)
@given(windows)
@pytest.mark.unit
def test_retrace_equals_tree_backup_for_a_greedy_target_and_uniform_behaviour(data):
    # With pi greedy, pi/mu is 0 or 1/mu >= 1, so min(1, pi/mu) = pi: the two traces agree
    # (for any mu > 0, uniform included). With a stochastic pi they differ (see above).
    r, discount, q, actions, continues, lam, _ = _random_window(data)
    pi = jax.vmap(exploration.greedy_probs)(q)
    mu = jnp.full(actions.shape, 1.0 / 3.0)
    a = multistep.corrected_return("retrace", r, discount, q, pi, actions, mu, continues, lam)
    b = multistep.corrected_return("tree_backup", r, discount, q, pi, actions, mu, continues,
                                   lam)
    assert float(a) == pytest.approx(float(b), rel=1e-6, abs=1e-6)


@pytest.mark.unit
@settings(max_examples=40, deadline=None)
@given(windows)
def test_control_variate_corrections_are_munos_operator_unrolled(data):
    # G_0 = r_0 + d_0 v_0 + sum_{t>=1} (prod_{j<t} d_j c_j) (r_t + d_t v_t - Q(s'_{t-1}, a_t)),
    # summed while the window continues: the recursion read forwards, in float64 numpy.
    r, discount, q, actions, continues, lam, mu = _random_window(data)
    pi = jax.nn.softmax(q)
    pi_taken = np.take_along_axis(np.asarray(pi, np.float64), np.asarray(actions)[:, None],
                                  axis=-1)[:, 0]
    v = np.sum(np.asarray(pi, np.float64) * np.asarray(q, np.float64), axis=-1)
    r64, d64, q64 = (np.asarray(x, np.float64) for x in (r, discount, q))
    n = len(r64)
    for correction in multistep.CONTROL_VARIATE:
        c = np.asarray(multistep.trace_coefficients(
            correction, lam, jnp.asarray(pi_taken, jnp.float32), mu,
            np.asarray(actions) == np.argmax(pi, axis=-1)), np.float64)
        expected, weight = r64[0] + d64[0] * v[0], 1.0
        for t in range(1, n):
            if not continues[t - 1]:
                break
            weight *= d64[t - 1] * c[t - 1]
            # actions[k] is a_{k+1}, the action taken at s'_k
            expected += weight * (r64[t] + d64[t] * v[t] - q64[t - 1, actions[t - 1]])
        got = multistep.corrected_return(correction, r, discount, q, pi, actions, mu, continues,
                                         lam)
        assert float(got) == pytest.approx(expected, rel=1e-4, abs=1e-4), correction


@pytest.mark.unit
def test_ratio_floor_keeps_a_zero_behaviour_probability_finite():
    tiny = float(jnp.finfo(jnp.float32).tiny)
    assert tiny == pytest.approx(2.0 ** -126)
    pi_taken, mu_taken = jnp.array([0.5, 0.0, 0.5]), jnp.array([0.0, 0.0, 0.25])
    greedy = jnp.array([True, False, True])
    retrace = multistep.trace_coefficients("retrace", 0.9, pi_taken, mu_taken, greedy)
    np.testing.assert_allclose(retrace, [0.9, 0.0, 0.9])  # 0 / max(0, tiny) = 0, not NaN
    ratio = multistep.trace_coefficients("importance_sampling", 1.0, pi_taken, mu_taken, greedy)
    assert np.isfinite(np.asarray(ratio)).all()
    np.testing.assert_allclose(ratio, [0.5 / tiny, 0.0, 2.0], rtol=1e-6)
    truncated = multistep.trace_coefficients("importance_sampling", 1.0, pi_taken, mu_taken,
                                             greedy, max_ratio=1.5)
    np.testing.assert_allclose(truncated, [1.5, 0.0, 1.5])


@pytest.mark.edge
def test_jit_and_no_jit_agree():
    args = (R, DISCOUNT, Q_NEXT, STOCHASTIC_PI, ACTIONS_NEXT, MU_NEXT, CONTINUES, 0.7)
    for correction in multistep.CORRECTIONS:
        eager = multistep.corrected_return(correction, *args)
        jitted = jax.jit(multistep.corrected_return, static_argnums=0)(correction, *args)
        assert float(eager) == pytest.approx(float(jitted), rel=1e-6)


@pytest.mark.unit
def test_stored_behaviour_probability_is_the_exploration_policys():
    # No learning (learning_starts beyond the run) and a constant epsilon: every stored
    # action_prob must be 1 - eps for the greedy action and eps / (|A| - 1) otherwise.
    agent_config = DQNConfig(hidden_sizes=(16,), learning_starts=10**6, buffer_size=512,
                             epsilon_schedule="constant", epsilon_start=0.3)
    train_config = TrainConfig(env="Acrobot-v1", num_envs=4, total_steps=256, eval_period=256,
                               num_eval_episodes=1, num_heldout_states=4)
    trainer = make_trainer(agent_config, train_config)
    runner, _ = jax.jit(trainer)(jax.random.PRNGKey(0))
    assert int(runner.buffer.size) == 256
    storage = jax.tree_util.tree_map(lambda x: x[:256], runner.buffer.storage)
    q = trainer.agent.q_values(runner.agent.params, storage.obs)
    greedy = np.asarray(jnp.argmax(q, axis=-1))
    expected = np.where(np.asarray(storage.action) == greedy, 0.7, 0.3 / 2)
    np.testing.assert_allclose(storage.action_prob, expected, rtol=1e-6)
    assert 0.55 < np.mean(np.asarray(storage.action) == greedy) < 0.85


# ----- the agent -------------------------------------------------------------------------
def _linear_params(w):
    return {"params": {"Dense_0": {"kernel": jnp.asarray(w, jnp.float32),
                                   "bias": jnp.zeros(2, jnp.float32)}}}


@pytest.mark.unit
def test_dqn_two_step_double_q_target_by_hand():
    agent = DQN(DQNConfig(hidden_sizes=(), double_q=True, n_step=2,
                          multi_step_correction="retrace", td_lambda=1.0), num_actions=2)
    online = _linear_params([[1.0, 0.0], [0.0, 1.0]])  # Q_online(s) = s
    target = _linear_params([[2.0, 0.0], [0.0, 3.0]])  # Q_target(s) = [2 s_0, 3 s_1]
    transitions = uniform.Transition(
        obs=jnp.array([[[1.0, 0.0], [0.0, 1.0]]]), action=jnp.array([[0, 0]]),
        reward=jnp.array([[1.0, 10.0]]), discount=jnp.array([[0.5, 0.5]]),
        next_obs=jnp.array([[[0.0, 1.0], [1.0, 0.0]]]), action_prob=jnp.array([[1.0, 0.5]]),
        last=jnp.array([[False, False]]))
    window = uniform.Window(transitions, jnp.array([[True, False]]))
    y = agent.targets(online, target, hyperparams(agent.config), window)
    # s'_0 = [0, 1]: online selects action 1; target values it 3; a_1 = 0 is not greedy,
    # so retrace with a greedy target cuts: y = 1 + 0.5 * 3 = 2.5
    assert float(y[0]) == pytest.approx(2.5)
    uncorrected = DQN(dataclasses.replace(agent.config, multi_step_correction="none"), 2)
    y = uncorrected.targets(online, target, hyperparams(uncorrected.config), window)
    # 1 + 0.5 * 10 + 0.25 * Q_target(s'_1 = [1, 0], argmax online = 0) = 1 + 5 + 0.25 * 2
    assert float(y[0]) == pytest.approx(6.5)


@pytest.mark.unit
def test_target_epsilon_makes_the_target_policy_epsilon_greedy():
    config = DQNConfig(hidden_sizes=(), double_q=False, target_epsilon=0.2)
    agent = DQN(config, num_actions=2)
    target = _linear_params([[2.0, 0.0], [0.0, 3.0]])
    transitions = uniform.Transition(
        obs=jnp.array([[[1.0, 0.0]]]), action=jnp.array([[0]]), reward=jnp.array([[1.0]]),
        discount=jnp.array([[0.5]]), next_obs=jnp.array([[[1.0, 1.0]]]),
        action_prob=jnp.array([[1.0]]), last=jnp.array([[False]]))
    y = agent.targets(target, target, hyperparams(config), uniform.Window(
        transitions, jnp.array([[False]])))
    # Q(s') = [2, 3]: v = 0.8 * 3 + 0.2 * 2 = 2.8; y = 1 + 0.5 * 2.8
    assert float(y[0]) == pytest.approx(2.4)


OFF_POLICY = qlearn.DQNConfig(
    hidden_sizes=(32,), learning_rate=1e-3, gamma=0.9, batch_size=128, buffer_size=2_000,
    learning_starts=200, train_period=4, target_update_period=40, loss="squared",
    epsilon_schedule="constant", epsilon_start=0.5, n_step=2, td_lambda=0.5,
    norm="none", learning_rate_decay=False)  # a constant step: these test the targets


def _off_policy_q(corrections):
    """Q(s0, .) learned on Probe-OffPolicy by one vmapped run per correction."""
    values = {}
    for correction in corrections:
        config = dataclasses.replace(OFF_POLICY, multi_step_correction=correction)
        result = qlearn.train(config, env="Probe-OffPolicy", seeds=2, total_steps=8_000,
                              eval_period=8_000, num_envs=4, num_eval_episodes=2,
                              num_heldout_states=8)
        agent = DQN(config, num_actions=2)
        q = jax.vmap(agent.q_values, in_axes=(0, None))(result.params, jnp.array([[1.0, 0.0]]))
        values[correction] = np.asarray(q)[:, 0]  # [seeds, actions]
    return values


@pytest.mark.slow
@pytest.mark.learning
def test_corrections_remove_the_off_policy_bias_of_n_step_targets():
    # Behaviour: epsilon 0.5 over two actions (each 0.5 at s1). Greedy target: Q(s0) = 0.9.
    # Uncorrected 2-step: 0.9 * E_mu[r_1] = 0. Peng (lambda 0.5): 0.9 * 0.5 * 1 = 0.45.
    # The corrected targets are exact here (the control variate cancels the reward noise);
    # tree_backup and watkins_q_lambda equal retrace for a greedy target (tested above).
    q = _off_policy_q(["none", "peng_q_lambda", "retrace", "importance_sampling"])
    assert abs(np.mean(q["none"])) < 0.15, q["none"]
    assert np.mean(q["peng_q_lambda"]) == pytest.approx(0.45, abs=0.1), q["peng_q_lambda"]
    for correction in ("retrace", "importance_sampling"):
        np.testing.assert_allclose(q[correction], 0.9, atol=0.03, err_msg=correction)


@pytest.mark.parametrize("correction", ["none", "retrace"])
@pytest.mark.edge
def test_n_step_truncation_bootstraps_in_the_loop(correction):
    # Probe-TimeLimit truncates every 5 steps; a 3-step window that crosses the truncation
    # must stop there and bootstrap, so Q = 1 / (1 - gamma) = 10 still.
    config = dataclasses.replace(OFF_POLICY, n_step=3, multi_step_correction=correction,
                                 learning_rate=3e-3, batch_size=32)
    result = qlearn.train(config, env="Probe-TimeLimit", total_steps=20_000, eval_period=20_000,
                          num_envs=4, num_eval_episodes=1, num_heldout_states=4)
    agent = DQN(config, num_actions=1)
    params = jax.tree_util.tree_map(lambda x: x[0], result.params)
    assert float(agent.q_values(params, jnp.zeros((1, 1)))[0, 0]) == pytest.approx(10.0, rel=0.05)


@pytest.mark.edge
def test_n_step_termination_stops_the_window_in_the_loop():
    # Probe-Terminate5 with 3-step windows: Q = 1 / (1 - 0.8 gamma) as for one step.
    config = dataclasses.replace(OFF_POLICY, n_step=3, learning_rate=3e-3, batch_size=32)
    result = qlearn.train(config, env="Probe-Terminate5", total_steps=20_000,
                          eval_period=20_000, num_envs=4, num_eval_episodes=1,
                          num_heldout_states=4)
    agent = DQN(config, num_actions=1)
    params = jax.tree_util.tree_map(lambda x: x[0], result.params)
    q = float(agent.q_values(params, jnp.zeros((1, 1)))[0, 0])
    # The obs hides time, so Q is the least-squares fixed point over the 5 time steps t:
    # the window from t sums the discounted rewards of min(3, 5 - t) steps and bootstraps
    # (gamma^3 Q) only for t = 0, 1, where the episode has not ended within it:
    # Q = [3 (1 + g + g^2) + (1 + g) + 1] / 5 + (2/5) g^3 Q  (= 3.11; one step gives 3.57).
    g = 0.9
    expected = ((3 * (1 + g + g * g) + (1 + g) + 1) / 5) / (1 - 0.4 * g ** 3)
    assert q == pytest.approx(expected, rel=0.05)


@pytest.mark.edge
def test_n_step_run_is_jit_parity_and_vmapped_seeds_differ():
    agent_config = DQNConfig(hidden_sizes=(16,), learning_starts=256, buffer_size=2_048,
                             n_step=3, multi_step_correction="retrace")
    train_config = TrainConfig(env="CartPole-v1", total_steps=1_024, eval_period=1_024,
                               num_seeds=2, num_eval_episodes=2, num_heldout_states=8)
    trainer = make_trainer(agent_config, train_config)
    hp = hyperparams(agent_config)
    keys = seed_keys(train_config)
    runner, _ = jax.jit(jax.vmap(trainer, in_axes=(0, None)))(keys, hp)
    kernels = np.asarray(runner.agent.params["params"]["Dense_0"]["kernel"])
    assert not np.allclose(kernels[0], kernels[1])
    with jax.disable_jit():
        # one gradient step, eager vs jitted, on the same sampled windows
        state = jax.tree_util.tree_map(lambda x: x[0], runner.agent)
        buffer = jax.tree_util.tree_map(lambda x: x[0], runner.buffer)
        window = trainer.agent.sample(buffer, jax.random.PRNGKey(5), train_config.num_envs)
        eager_state, eager = trainer.agent.update(state, hp, window)
    jit_state, jitted = jax.jit(trainer.agent.update)(state, hp, window)
    assert float(eager["loss"]) == pytest.approx(float(jitted["loss"]), rel=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(eager_state), jax.tree_util.tree_leaves(jit_state)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
