"""Quantile distributional RL (QR-DQN and IQN; Dabney et al. 2018a, 2018b) for one
unbatched example.

The return of (s, a) is represented by N quantile values theta_i(s, a) at fractions
tau_i in [0, 1]: QR-DQN fixes them at the midpoints tau_hat_i = (2i + 1) / (2N) of N
equal bins ("Distributional Reinforcement Learning with Quantile Regression", Lemma 2);
IQN samples them, tau ~ U[0, 1), and feeds the network the cosine embedding
cos(pi i tau), i = 0 .. 63 ("Implicit Quantile Networks for Distributional Reinforcement
Learning", eq. 4), optionally after a risk distortion beta(tau) (IQN, section 3.1).

The n-step target of a window (rewards r_k, discounts discount_k, 0 at a termination)
shifts and scales each of the N' bootstrap quantile values theta_j(s'_m, a*) of the step
m the window bootstraps at,

    T theta_j = R + D theta_j,  R = sum_{k<=m} (prod_{l<k} discount_l) r_k,
                                D = prod_{k<=m} discount_k,

R and D being the uncorrected n-step return of ``qlearn.core.multistep`` with values 0
and 1 (as for C51 in ``qlearn.core.distributional``; a termination gives D = 0 so every
target is R, a truncation keeps D and bootstraps from the pre-reset s'_m). No projection
is needed: the targets are samples of the target distribution.

The loss is the quantile-regression Huber loss of the pairwise errors
u_ij = T theta_j - theta_i(s_0, a_0),

    rho^kappa_tau(u) = |tau - 1{u < 0}| L_kappa(u) / kappa,
    L_kappa(u) = 0.5 u^2 if |u| <= kappa else kappa (|u| - 0.5 kappa),
    loss = sum_i mean_j rho^kappa_{tau_i}(u_ij)

(IQN eq. 3, with its 1/kappa). For kappa -> 0 it is the quantile (pinball) loss
|tau - 1{u < 0}| |u|, which ``kappa = 0`` gives exactly. With the usual kappa = 1 the
1/kappa changes nothing; for other kappa it scales the loss by 1/kappa compared with
rlax's ``quantile_regression_loss`` and Dopamine's JAX QR-DQN agent, which leave it out
(Dopamine's IQN agent divides by kappa, as here). Dividing keeps each pairwise gradient
|tau - 1{u < 0}| clip(u / kappa, -1, 1) / N' bounded by 1 / N' whatever kappa is.
Q(s, a) = mean_i theta_i(s, a) (with sampled fractions, a Monte-Carlo estimate).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qlearn.core import multistep
from qlearn.core.choices import RISK_DISTORTIONS


def midpoints(num_quantiles: int):
    """QR-DQN's fixed fractions tau_hat_i = (2i + 1) / (2N), i = 0 .. N-1 (Dabney et al.
    2018a, Lemma 2: the quantiles at the bin midpoints minimise the 1-Wasserstein
    distance to the true distribution). Returns [num_quantiles]."""
    return (jnp.arange(num_quantiles, dtype=jnp.float32) + 0.5) / num_quantiles


def quantile_q_values(quantiles, weights=None):
    """Q from quantile values over the last axis: mean_i theta_i, or sum_i w_i theta_i.

    Args:
      quantiles: [..., N] quantile values theta_i.
      weights: optional [..., N] (or broadcastable) weights summing to 1 over the last
        axis (e.g. the widths of non-uniform quantile bins); None is 1 / N each.
    Returns:
      [...] the expected values.
    """
    if weights is None:
        return jnp.mean(quantiles, axis=-1)
    return jnp.sum(weights * quantiles, axis=-1)


def quantile_huber_loss(pred, target, taus, kappa=1.0):
    """Quantile-regression Huber loss of one example, sum_i mean_j rho^kappa_{tau_i}(u_ij).

    rho^kappa_tau(u) = |tau - 1{u < 0}| L_kappa(u) / kappa with u_ij = target_j - pred_i
    and L_kappa the Huber loss (Dabney et al. 2018b, IQN eq. 3; QR-DQN's loss with the
    1/kappa), summed over the N predicted quantiles and averaged over the N' target
    samples; kappa = 0 gives the pinball loss |tau - 1{u < 0}| |u| (see the module
    docstring for how this compares with rlax and Dopamine). The same loss serves QR-DQN
    (taus = ``midpoints(N)``) and IQN (taus sampled, N and N' free).

    Gradients do not flow into ``target`` or ``taus``; they flow into ``pred``, as the
    analytic d loss / d pred_i = -mean_j |tau_i - 1{u_ij < 0}| clip(u_ij / kappa, -1, 1),
    computed in the same pass over the [N, N'] errors as the loss (``_loss_and_gradient``)
    instead of by differentiating through them.

    Args:
      pred: [N] quantile values theta_i(s_0, a_0) of the online network.
      target: [N'] target samples T theta_j (e.g. ``n_step_target``).
      taus: [N] the fractions tau_i that ``pred`` is at.
      kappa: scalar Huber threshold >= 0 (may be traced).
    Returns:
      scalar loss.
    """
    return _quantile_huber_loss(pred, target, taus, jnp.asarray(kappa, jnp.result_type(pred)))


def quantile_huber_losses(pred, target, taus, kappa=1.0):
    """``quantile_huber_loss`` of each example of a batch: pred [B, N], target [B, N'],
    taus [B, N] -> [B].

    On a CPU the examples go through one at a time (``jax.lax.map``), so that each one's
    [N, N'] errors stay in the cache: a whole [B, N, N'] block of QR-DQN's 200 x 200
    quantiles is several megabytes, and computing it at once is about ten times slower
    there (``benchmarks/quantile_loss.py``). Elsewhere the batch is one block (``vmap``).
    """
    def one(example):
        return quantile_huber_loss(*example, kappa)

    examples = (pred, target, taus)
    if jax.default_backend() == "cpu":
        return jax.lax.map(one, examples)
    return jax.vmap(one)(examples)


def _loss_and_gradient(pred, target, taus, kappa):
    """The loss of ``quantile_huber_loss`` and its gradient [N] with respect to pred."""
    errors = target[None, :] - pred[:, None]  # u_ij: [N, N']
    abs_errors = jnp.abs(errors)
    # L_kappa(u) / kappa = 0.5 min(|u|, kappa)^2 / kappa + (|u| - min(|u|, kappa)): the
    # Huber loss over kappa, written so that kappa = 0 is exactly |u| (the quadratic part
    # is then 0 over a positive floor, not 0 / 0); its derivative in u is
    # clip(u / kappa, -1, 1), sign(u) for kappa = 0.
    quadratic = jnp.minimum(abs_errors, kappa)
    scale = jnp.maximum(kappa, jnp.finfo(abs_errors.dtype).tiny)
    huber = 0.5 * jnp.square(quadratic) / scale + (abs_errors - quadratic)
    weight = jnp.abs(taus[:, None] - (errors < 0).astype(errors.dtype))
    loss = jnp.sum(jnp.mean(weight * huber, axis=-1))
    gradient = -jnp.mean(weight * jnp.clip(errors / scale, -1.0, 1.0), axis=-1)
    return loss, gradient


@jax.custom_vjp
def _quantile_huber_loss(pred, target, taus, kappa):
    return _loss_and_gradient(pred, target, taus, kappa)[0]


def _backward(gradient, cotangent):
    return cotangent * gradient, None, None, None


# forward: the loss and, kept for the backward pass, its gradient
_quantile_huber_loss.defvjp(_loss_and_gradient, _backward)


def n_step_target(r_t, discount_t, quantiles_t, continues_t):
    """The n-step quantile target R + D theta(s'_m) of one window (gradients stopped).

    Args:
      r_t: [n] rewards r_k.
      discount_t: [n] discounts (0 at a termination, gamma otherwise).
      quantiles_t: [n, N'] bootstrap quantile values theta_j(s'_k, a*_k) of the next
        states under the target policy's chosen action a*_k (e.g. the target network's
        values at the greedy action of their mean); only row m is used.
      continues_t: [n] bool, step k+1 continues step k's episode in the window.
    Returns:
      [N'] target samples T theta_j = R + D theta_j(s'_m) (module docstring).
    """
    reward_sum, discount, m = multistep.bootstrap_terms(r_t, discount_t, continues_t)
    return jax.lax.stop_gradient(reward_sum + discount * quantiles_t[m])


def sample_fractions(key, num: int):
    """IQN's sampled fractions tau ~ U[0, 1) (Dabney et al. 2018b). Returns [num]."""
    return jax.random.uniform(key, (num,))


def cosine_features(taus, embedding_dim: int = 64):
    """IQN's cosine embedding cos(pi i tau), i = 0 .. embedding_dim - 1 (Dabney et al.
    2018b, eq. 4, before the network's ReLU(Linear(.)) layer, which is not here).

    Feature i = 0 is the constant 1 as in the paper (Dopamine's network uses i = 1 ..
    embedding_dim instead; the constant is then left to the layer's bias).

    Args:
      taus: [...] fractions.
      embedding_dim: number of features.
    Returns:
      [..., embedding_dim] features.
    """
    frequencies = jnp.arange(embedding_dim, dtype=jnp.float32)
    return jnp.cos(jnp.pi * frequencies * jnp.asarray(taus)[..., None])


def distort(taus, risk: str, eta=0.0):
    """IQN's risk distortions beta(tau) of the sampled fractions (Dabney et al. 2018b,
    section 3.1): acting on mean_k Z_{beta(tau_k)} is acting on a distorted expectation.

      neutral: tau (eta unused)
      cvar:    eta tau, eta in (0, 1]: the conditional value at risk of the lowest eta
               fraction (risk-averse; eta = 1 is neutral)
      wang:    Phi(Phi^-1(tau) + eta), Phi the standard normal CDF (Wang 2000): eta < 0
               risk-averse, eta > 0 risk-seeking, eta = 0 neutral
      pow:     tau^(1 / (1 + |eta|)) for eta >= 0 (risk-seeking),
               1 - (1 - tau)^(1 / (1 + |eta|)) for eta < 0 (risk-averse)
      cpw:     tau^eta / (tau^eta + (1 - tau)^eta)^(1 / eta) (Tversky & Kahneman 1992;
               the IQN paper uses eta = 0.71), eta > 0

    Args:
      taus: [...] fractions in [0, 1].
      risk: one of RISK_DISTORTIONS (static).
      eta: scalar distortion parameter (may be traced).
    Returns:
      [...] distorted fractions in [0, 1].
    """
    if risk == "neutral":
        return taus
    if risk == "cvar":
        return eta * taus
    if risk == "wang":
        return jax.scipy.stats.norm.cdf(jax.scipy.stats.norm.ppf(taus) + eta)
    if risk == "pow":
        exponent = 1.0 / (1.0 + jnp.abs(eta))
        return jnp.where(eta >= 0, taus ** exponent, 1.0 - (1.0 - taus) ** exponent)
    if risk == "cpw":
        powered = taus ** eta
        return powered / (powered + (1.0 - taus) ** eta) ** (1.0 / eta)
    raise ValueError(f"unknown risk distortion {risk!r}; "
                     f"allowed: {', '.join(RISK_DISTORTIONS)}")
