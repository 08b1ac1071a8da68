"""Quantile distributional RL (QR-DQN, IQN): the quantile Huber loss by hand, against a
float64 NumPy reference and against rlax; the n-step quantile target at episode ends;
midpoints, IQN's cosine features, sampled fractions and risk distortions."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from qlearn.core import quantile

# The two-quantile example: taus (0.25, 0.75), pred (0, 1), target (0.5, 2).
TAUS = jnp.array([0.25, 0.75])
PRED = jnp.array([0.0, 1.0])
TARGET = jnp.array([0.5, 2.0])


def _reference_loss(pred, target, taus, kappa):
    """sum_i mean_j |tau_i - 1{u_ij < 0}| L_kappa(u_ij) / kappa, u_ij = target_j - pred_i,
    by loops in float64 (kappa = 0: the pinball loss |tau_i - 1{u_ij < 0}| |u_ij|)."""
    pred, target, taus = (np.asarray(x, np.float64) for x in (pred, target, taus))
    total = 0.0
    for i in range(len(pred)):
        row = 0.0
        for j in range(len(target)):
            u = target[j] - pred[i]
            weight = abs(taus[i] - (1.0 if u < 0 else 0.0))
            if kappa == 0:
                row += weight * abs(u)
            elif abs(u) <= kappa:
                row += weight * 0.5 * u * u / kappa
            else:
                row += weight * kappa * (abs(u) - 0.5 * kappa) / kappa
        total += row / len(target)
    return total


# ----- tier 1: hand-computed numbers -------------------------------------------------------
@pytest.mark.unit
def test_quantile_huber_loss_two_quantiles_by_hand():
    # u_ij = target_j - pred_i: i = 0 (tau 0.25): u = 0.5, 2.0; i = 1 (tau 0.75): u = -0.5, 1.0
    # weights |tau_i - 1{u < 0}|: i = 0: 0.25, 0.25; i = 1: |0.75 - 1| = 0.25, 0.75
    # kappa = 1: L(0.5) = 0.125, L(2) = 1 * (2 - 0.5) = 1.5, L(-0.5) = 0.125, L(1) = 0.5
    #   rho: i = 0: 0.25 * 0.125 = 0.03125, 0.25 * 1.5 = 0.375 -> mean 0.203125
    #        i = 1: 0.25 * 0.125 = 0.03125, 0.75 * 0.5 = 0.375 -> mean 0.203125
    #   loss = 0.40625
    assert float(quantile.quantile_huber_loss(PRED, TARGET, TAUS, 1.0)) == \
        pytest.approx(0.40625, abs=1e-7)
    # kappa = 2 (pins the 1/kappa): L(0.5) = 0.125, L(2) = 0.5 * 4 = 2 (|u| <= kappa),
    #   L(-0.5) = 0.125, L(1) = 0.5, each divided by 2:
    #   i = 0: 0.25 * 0.0625 = 0.015625, 0.25 * 1 = 0.25 -> mean 0.1328125
    #   i = 1: 0.25 * 0.0625 = 0.015625, 0.75 * 0.25 = 0.1875 -> mean 0.1015625
    #   loss = 0.234375 (without the 1/kappa it would be twice that, 0.46875)
    assert float(quantile.quantile_huber_loss(PRED, TARGET, TAUS, 2.0)) == \
        pytest.approx(0.234375, abs=1e-7)
    # kappa = 0, the pinball loss weight * |u|:
    #   i = 0: 0.25 * 0.5 = 0.125, 0.25 * 2 = 0.5 -> mean 0.3125
    #   i = 1: 0.25 * 0.5 = 0.125, 0.75 * 1 = 0.75 -> mean 0.4375
    #   loss = 0.75
    assert float(quantile.quantile_huber_loss(PRED, TARGET, TAUS, 0.0)) == \
        pytest.approx(0.75, abs=1e-7)


@pytest.mark.unit
def test_quantile_huber_loss_gradient_by_hand_and_none_into_the_target():
    # d loss / d pred_i = -mean_j |tau_i - 1{u_ij < 0}| clip(u_ij / kappa, -1, 1), kappa = 1:
    #   i = 0: -(0.25 * 0.5 + 0.25 * 1) / 2 = -0.1875
    #   i = 1: -(0.25 * -0.5 + 0.75 * 1) / 2 = -0.3125
    grad_pred, grad_target = jax.grad(quantile.quantile_huber_loss, argnums=(0, 1))(
        PRED, TARGET, TAUS, 1.0)
    np.testing.assert_allclose(grad_pred, [-0.1875, -0.3125], atol=1e-7)
    np.testing.assert_array_equal(grad_target, [0.0, 0.0])
    # kappa = 0 (the pinball loss): -mean_j |tau_i - 1{u < 0}| sign(u):
    #   i = 0: -(0.25 + 0.25) / 2 = -0.25;  i = 1: -(-0.25 + 0.75) / 2 = -0.25
    grad_pred = jax.grad(quantile.quantile_huber_loss)(PRED, TARGET, TAUS, 0.0)
    np.testing.assert_allclose(grad_pred, [-0.25, -0.25], atol=1e-7)
    assert np.all(np.isfinite(grad_pred))


@pytest.mark.unit
def test_pinball_loss_is_minimised_at_the_empirical_quantiles():
    # targets 0 .. 9; at the midpoints of N = 4 (0.125, 0.375, 0.625, 0.875) the
    # tau-quantile of ten equally weighted points is the value whose CDF step crosses tau:
    # 1 (0.1 < 0.125 < 0.2), 3 (0.3 < 0.375 < 0.4), 6 (0.6 < 0.625 < 0.7),
    # 8 (0.8 < 0.875 < 0.9)
    target = jnp.arange(10.0)
    taus = quantile.midpoints(4)
    grid = jnp.arange(-2.0, 12.0, 0.25)
    # the loss is a sum of one term per i: vary one predicted quantile at a time
    per_quantile = jax.vmap(lambda tau: jax.vmap(
        lambda value: quantile.quantile_huber_loss(value[None], target, tau[None], 0.0))(grid))
    losses = per_quantile(taus)  # [4, grid]
    np.testing.assert_array_equal(grid[jnp.argmin(losses, axis=1)], [1.0, 3.0, 6.0, 8.0])


@pytest.mark.unit
def test_n_step_target_by_hand():
    r, gamma = jnp.array([1.0, 1.0, 1.0]), 0.5
    # bootstrap quantile values theta(s'_k) of the three next states
    quantiles_t = jnp.array([[0.0, 1.0], [2.0, 4.0], [-2.0, 6.0]])
    # whole window: R = 1 + 0.5 + 0.25 = 1.75, D = 0.125, bootstrap from s'_2:
    # 1.75 + 0.125 * (-2, 6) = (1.5, 2.5)
    out = quantile.n_step_target(r, jnp.full(3, gamma), quantiles_t,
                                 jnp.array([True, True, False]))
    np.testing.assert_allclose(out, [1.5, 2.5], atol=1e-6)
    # truncation at step 1 (discount kept, the window stops): R = 1.5, D = 0.25, bootstrap
    # from the pre-reset s'_1: 1.5 + 0.25 * (2, 4) = (2.0, 2.5)
    out = quantile.n_step_target(r, jnp.full(3, gamma), quantiles_t,
                                 jnp.array([True, False, False]))
    np.testing.assert_allclose(out, [2.0, 2.5], atol=1e-6)
    # one step, continuing: r + gamma theta(s'_0) = 1 + 0.5 * (0, 1) = (1.0, 1.5)
    out = quantile.n_step_target(r[:1], jnp.full(1, gamma), quantiles_t[:1],
                                 jnp.array([False]))
    np.testing.assert_allclose(out, [1.0, 1.5], atol=1e-6)


@pytest.mark.unit
def test_midpoints_exact():
    np.testing.assert_array_equal(quantile.midpoints(4), [0.125, 0.375, 0.625, 0.875])
    np.testing.assert_array_equal(quantile.midpoints(1), [0.5])
    assert quantile.midpoints(200).shape == (200,)


@pytest.mark.unit
def test_quantile_q_values_mean_and_weights():
    quantiles = jnp.array([[1.0, 2.0, 6.0], [0.0, -3.0, 3.0]])  # two actions, N = 3
    np.testing.assert_allclose(quantile.quantile_q_values(quantiles), [3.0, 0.0], atol=1e-6)
    # weights 0.5, 0.25, 0.25: 0.5 + 0.5 + 1.5 = 2.5; 0 - 0.75 + 0.75 = 0
    weights = jnp.array([0.5, 0.25, 0.25])
    np.testing.assert_allclose(quantile.quantile_q_values(quantiles, weights), [2.5, 0.0],
                               atol=1e-6)


@pytest.mark.unit
def test_cosine_features_shape_and_values():
    features = quantile.cosine_features(jnp.array([0.0, 0.5, 1.0 / 3.0]))
    assert features.shape == (3, 64)
    np.testing.assert_array_equal(features[0], np.ones(64))  # tau = 0: cos(0) = 1
    # tau = 0.5: cos(0) = 1, cos(pi / 2) = 0, cos(pi) = -1, cos(3 pi / 2) = 0
    np.testing.assert_allclose(features[1, :4], [1.0, 0.0, -1.0, 0.0], atol=1e-6)
    # tau = 1/3, i = 1: cos(pi / 3) = 0.5; i = 3: cos(pi) = -1
    assert float(features[2, 1]) == pytest.approx(0.5, abs=1e-6)
    assert float(features[2, 3]) == pytest.approx(-1.0, abs=1e-6)
    assert quantile.cosine_features(jnp.zeros((2, 5)), embedding_dim=8).shape == (2, 5, 8)


@pytest.mark.unit
def test_sample_fractions_are_uniform_in_the_unit_interval():
    key = jax.random.PRNGKey(0)
    taus = quantile.sample_fractions(key, 64)
    assert taus.shape == (64,)
    assert float(taus.min()) >= 0.0 and float(taus.max()) < 1.0
    np.testing.assert_array_equal(taus, quantile.sample_fractions(key, 64))
    assert not np.array_equal(taus, quantile.sample_fractions(jax.random.PRNGKey(1), 64))
    many = quantile.sample_fractions(key, 100_000)
    # mean 1/2 and variance 1/12; standard errors about 0.0009 and 0.0003
    assert float(many.mean()) == pytest.approx(0.5, abs=0.005)
    assert float(many.var()) == pytest.approx(1.0 / 12.0, abs=0.002)


@pytest.mark.unit
def test_risk_distortions_by_hand():
    taus = jnp.array([0.0, 0.2, 0.5, 1.0])
    np.testing.assert_array_equal(quantile.distort(taus, "neutral"), taus)
    # cvar(0.25): 0.25 tau
    np.testing.assert_allclose(quantile.distort(taus, "cvar", 0.25), [0.0, 0.05, 0.125, 0.25],
                               atol=1e-7)
    # wang(0) is the identity; wang(eta) at tau = 0.5 is Phi(eta): Phi(-1) = 0.158655...
    np.testing.assert_allclose(quantile.distort(taus, "wang", 0.0), taus, atol=1e-6)
    assert float(quantile.distort(jnp.array(0.5), "wang", -1.0)) == \
        pytest.approx(0.15865525, abs=1e-6)
    # pow(1): tau^(1/2) (risk-seeking): sqrt(0.2) = 0.4472136, sqrt(0.5) = 0.7071068
    np.testing.assert_allclose(quantile.distort(taus, "pow", 1.0),
                               [0.0, 0.4472136, 0.7071068, 1.0], atol=1e-6)
    # pow(-1): 1 - (1 - tau)^(1/2) (risk-averse): 1 - sqrt(0.8) = 0.1055728
    np.testing.assert_allclose(quantile.distort(taus, "pow", -1.0),
                               [0.0, 0.1055728, 1.0 - 0.7071068, 1.0], atol=1e-6)
    # cpw(0.71) at tau = 0.5: 0.5^0.71 / (2 * 0.5^0.71)^(1/0.71) = 2^(0.29 - 1/0.71)
    # = 0.4605882 (below 0.5: the low fractions weigh more)
    assert float(quantile.distort(jnp.array(0.5), "cpw", 0.71)) == \
        pytest.approx(0.4605882, abs=1e-6)
    np.testing.assert_allclose(quantile.distort(jnp.array([0.0, 1.0]), "cpw", 0.71),
                               [0.0, 1.0], atol=1e-6)


# ----- tier 2: edge cases, references, parity -----------------------------------------------
@pytest.mark.edge
@pytest.mark.parametrize("num_pred,num_target", [(1, 1), (2, 3), (5, 1), (8, 8), (32, 64),
                                                 (64, 64)])
@pytest.mark.parametrize("kappa", [0.0, 0.5, 1.0, 2.5])
def test_loss_matches_numpy_reference(num_pred, num_target, kappa):
    keys = jax.random.split(jax.random.PRNGKey(num_pred * 100 + num_target), 3)
    pred = 2.0 * jax.random.normal(keys[0], (num_pred,))
    target = 2.0 * jax.random.normal(keys[1], (num_target,))
    taus = jax.random.uniform(keys[2], (num_pred,))
    loss = quantile.quantile_huber_loss(pred, target, taus, kappa)
    assert loss.shape == ()
    assert float(loss) == pytest.approx(_reference_loss(pred, target, taus, kappa),
                                        rel=1e-5, abs=1e-5)


@pytest.mark.edge
def test_n_step_target_termination_inside_the_window_bootstraps_nothing():
    r, gamma = jnp.array([1.0, 2.0, 4.0]), 0.5
    quantiles_t = jnp.array([[10.0, 20.0, 30.0], [-7.0, 0.0, 7.0], [100.0, 200.0, 300.0]])
    # termination at step 1: R = 1 + 0.5 * 2 = 2, D = 0: every target is 2 (step 2, which
    # belongs to the next episode, and every theta are ignored)
    out = quantile.n_step_target(r, jnp.array([gamma, 0.0, gamma]), quantiles_t,
                                 jnp.array([True, False, False]))
    np.testing.assert_allclose(out, [2.0, 2.0, 2.0], atol=1e-6)
    # termination at the window's first step: R = r_0 = 1
    out = quantile.n_step_target(r, jnp.array([0.0, gamma, gamma]), quantiles_t,
                                 jnp.array([False, False, False]))
    np.testing.assert_allclose(out, [1.0, 1.0, 1.0], atol=1e-6)
    # termination at the last step: R = 1 + 1 + 1 = 3
    out = quantile.n_step_target(r, jnp.array([gamma, gamma, 0.0]), quantiles_t,
                                 jnp.array([True, True, False]))
    np.testing.assert_allclose(out, [3.0, 3.0, 3.0], atol=1e-6)


@pytest.mark.edge
def test_n_step_target_stops_gradients():
    r, discount = jnp.array([1.0, 2.0]), jnp.full(2, 0.9)
    continues = jnp.array([True, False])

    def total(quantiles_t):
        return jnp.sum(quantile.n_step_target(r, discount, quantiles_t, continues))

    np.testing.assert_array_equal(jax.grad(total)(jnp.ones((2, 3))), np.zeros((2, 3)))


@pytest.mark.edge
@pytest.mark.parametrize("kappa", [0.0, 1.0, 2.5])
def test_loss_jit_and_vmap_parity(kappa):
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    pred = jax.random.normal(keys[0], (4, 8))
    target = 3.0 * jax.random.normal(keys[1], (4, 16))
    taus = jax.random.uniform(keys[2], (4, 8))
    eager = [float(quantile.quantile_huber_loss(p, t, u, kappa))
             for p, t, u in zip(pred, target, taus)]
    # kappa traced: one program for every kappa, including 0
    jitted = jax.jit(quantile.quantile_huber_loss)
    np.testing.assert_allclose(
        [float(jitted(p, t, u, kappa)) for p, t, u in zip(pred, target, taus)], eager,
        rtol=1e-6, atol=1e-7)
    batched = jax.jit(jax.vmap(quantile.quantile_huber_loss, in_axes=(0, 0, 0, None)))
    np.testing.assert_allclose(batched(pred, target, taus, kappa), eager, rtol=1e-6, atol=1e-7)
    # a batch of one
    np.testing.assert_allclose(batched(pred[:1], target[:1], taus[:1], kappa), eager[:1],
                               rtol=1e-6, atol=1e-7)
    grad_eager = jax.grad(quantile.quantile_huber_loss)(pred[0], target[0], taus[0], kappa)
    grad_jit = jax.jit(jax.grad(quantile.quantile_huber_loss))(pred[0], target[0], taus[0],
                                                               kappa)
    np.testing.assert_allclose(grad_jit, grad_eager, rtol=1e-6, atol=1e-7)
    assert np.all(np.isfinite(grad_jit))


@pytest.mark.edge
@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_batched_losses_match_each_example_in_either_layout(monkeypatch, backend):
    # quantile_huber_losses takes the examples one at a time on a CPU and as one block
    # elsewhere; both give each example's loss and its gradient, under an outer vmap (the
    # seeds) and with kappa traced, at QR-DQN's 200 x 200 quantiles.
    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    pred = jax.random.normal(keys[0], (2, 5, 200))
    target = 3.0 * jax.random.normal(keys[1], (2, 5, 200))
    taus = jnp.broadcast_to(quantile.midpoints(200), (2, 5, 200))

    def mean_loss(p, t, u, kappa):
        return jnp.mean(quantile.quantile_huber_losses(p, t, u, kappa))

    for kappa in (0.0, 1.0):
        losses = jax.jit(jax.vmap(quantile.quantile_huber_losses, in_axes=(0, 0, 0, None)))(
            pred, target, taus, kappa)
        expected = [[_reference_loss(pred[s, b], target[s, b], taus[s, b], kappa)
                     for b in range(5)] for s in range(2)]
        np.testing.assert_allclose(losses, expected, rtol=1e-5)
        grads = jax.jit(jax.vmap(jax.grad(mean_loss), in_axes=(0, 0, 0, None)))(
            pred, target, taus, kappa)
        by_example = jax.vmap(jax.vmap(jax.grad(quantile.quantile_huber_loss),
                                       in_axes=(0, 0, 0, None)), in_axes=(0, 0, 0, None))(
            pred, target, taus, kappa)
        np.testing.assert_allclose(grads, by_example / 5, rtol=1e-5, atol=1e-9)
        assert float(jnp.max(jnp.abs(grads))) > 0


@pytest.mark.edge
def test_iqn_shapes_sampled_fractions_and_unequal_sample_counts():
    # IQN: N = 64 sampled fractions for the online quantiles, N' = 32 target samples
    key_tau, key_pred, key_target = jax.random.split(jax.random.PRNGKey(3), 3)
    taus = quantile.distort(quantile.sample_fractions(key_tau, 64), "cvar", 0.5)
    assert float(taus.max()) < 0.5
    pred = jax.random.normal(key_pred, (64,))
    target = jax.random.normal(key_target, (32,))
    loss = quantile.quantile_huber_loss(pred, target, taus, 1.0)
    assert float(loss) == pytest.approx(_reference_loss(pred, target, taus, 1.0), rel=1e-5)
    assert quantile.cosine_features(taus).shape == (64, 64)


@pytest.mark.edge
def test_unknown_risk_distortion_is_refused():
    with pytest.raises(ValueError, match="unknown risk distortion 'optimistic'.*cvar"):
        quantile.distort(jnp.array([0.5]), "optimistic", 1.0)


@pytest.mark.edge
@pytest.mark.parametrize("num_pred,num_target", [(1, 1), (2, 3), (8, 8), (32, 64), (64, 32)])
@pytest.mark.parametrize("kappa", [0.0, 0.5, 1.0, 2.5])
def test_loss_matches_rlax(num_pred, num_target, kappa):
    rlax = pytest.importorskip("rlax")
    keys = jax.random.split(jax.random.PRNGKey(num_pred + 1000 * num_target), 3)
    pred = 2.0 * jax.random.normal(keys[0], (num_pred,))
    target = 2.0 * jax.random.normal(keys[1], (num_target,))
    taus = jax.random.uniform(keys[2], (num_pred,))
    # rlax leaves out the 1/kappa of the Huber term (its huber_param = 0 is the pinball loss)
    theirs = rlax.quantile_regression_loss(pred, taus, target, huber_param=kappa)
    if kappa > 0:
        theirs = theirs / kappa
    ours = quantile.quantile_huber_loss(pred, target, taus, kappa)
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-5)
    grad_ours = jax.grad(quantile.quantile_huber_loss)(pred, target, taus, kappa)
    grad_theirs = jax.grad(rlax.quantile_regression_loss)(pred, taus, target, kappa)
    np.testing.assert_allclose(grad_ours, grad_theirs / (kappa if kappa > 0 else 1.0),
                               rtol=1e-5, atol=1e-5)


@pytest.mark.edge
@pytest.mark.parametrize("num_pred,num_target", [(4, 4), (8, 16)])
def test_one_step_target_and_loss_match_rlax_quantile_q_learning(num_pred, num_target):
    rlax = pytest.importorskip("rlax")
    num_actions, kappa = 3, 1.0
    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    dist_q_tm1 = jax.random.normal(keys[0], (num_pred, num_actions))  # rlax: [N, A]
    dist_q_t = jax.random.normal(keys[1], (num_target, num_actions))
    selector = jax.random.normal(keys[2], (num_target, num_actions))
    taus = quantile.midpoints(num_pred)
    for a_tm1, r_t, discount_t in itertools.product([0, 2], [0.0, -1.5], [0.0, 0.9]):
        theirs = rlax.quantile_q_learning(dist_q_tm1, taus, a_tm1, r_t, discount_t, selector,
                                          dist_q_t, huber_param=kappa)
        a_t = jnp.argmax(quantile.quantile_q_values(selector.T))
        target = quantile.n_step_target(jnp.array([r_t]), jnp.array([discount_t]),
                                        dist_q_t[:, a_t][None], jnp.array([False]))
        ours = quantile.quantile_huber_loss(dist_q_tm1[:, a_tm1], target, taus, kappa)
        np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-5)


# ----- tier 3: learning ------------------------------------------------------------------
@pytest.mark.learning
@pytest.mark.parametrize("kappa", [0.0, 1.0])
def test_gradient_descent_finds_the_loss_minimiser_of_a_sample(kappa):
    # 4096 standard-normal targets; N = 8 midpoint quantiles learnt by plain gradient
    # descent from 0. With kappa = 0 the minimiser is the sample's tau-quantile. With
    # kappa = 1 it is not a quantile (on this sample 0.04 to 0.32 nearer the middle):
    # it is the root theta of the first-order condition
    # mean_j |tau - 1{u_j < 0}| clip(u_j / kappa, -1, 1) = 0, u_j = z_j - theta,
    # found here by bisection in float64.
    target = jax.random.normal(jax.random.PRNGKey(5), (4096,))
    taus = quantile.midpoints(8)
    optimiser = optax.sgd(0.05)
    grad = jax.grad(quantile.quantile_huber_loss)

    def step(carry, _):
        pred, opt_state = carry
        updates, opt_state = optimiser.update(grad(pred, target, taus, kappa), opt_state)
        return (optax.apply_updates(pred, updates), opt_state), None

    pred0 = jnp.zeros(8)
    (pred, _), _ = jax.jit(lambda: jax.lax.scan(step, (pred0, optimiser.init(pred0)), None,
                                                length=3000))()
    samples = np.asarray(target, np.float64)
    if kappa == 0:
        expected = np.quantile(samples, np.asarray(taus, np.float64))
    else:
        expected = [_huber_quantile(samples, tau, kappa)
                    for tau in np.asarray(taus, np.float64)]
    np.testing.assert_allclose(pred, expected, atol=0.01)
    assert np.all(np.diff(np.asarray(pred)) > 0)


def _huber_quantile(samples, tau, kappa):
    """The theta where mean_j |tau - 1{u_j < 0}| clip(u_j / kappa, -1, 1) = 0, u_j =
    samples_j - theta (decreasing in theta), by bisection in float64."""
    def condition(theta):
        u = samples - theta
        return np.mean(np.abs(tau - (u < 0)) * np.clip(u / kappa, -1.0, 1.0))

    low, high = samples.min(), samples.max()
    for _ in range(100):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if condition(middle) > 0 else (low, middle)
    return 0.5 * (low + high)
