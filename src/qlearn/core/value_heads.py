"""What a Q-network's head means, as strategies: each gives the network's outputs per
action, Q for acting and evaluation, the bootstrap target of a replay window (double Q and
n-step returns included), the loss, the per-window error that sets priorities and the
size of the TD error that the trackers report (``abs_td``: |mean of the target - Q(s, a)|,
one number every head can give).

* ``ScalarHead``: the outputs are Q(s, a) [B, A]; the target is the (corrected) n-step
  return of ``qlearn.core.multistep``; the loss is the TD loss; the error the TD error.
* ``CategoricalHead`` (C51, Bellemare et al. 2017): logits [B, A, K] on a fixed support;
  Q is the mean; the target is the projected n-step distribution
  (``qlearn.core.distributional``); loss and error are the cross-entropy.
* ``QuantileHead`` (QR-DQN, Dabney et al. 2018): quantile values [B, A, N] at the fixed
  midpoints (2i + 1) / (2N); Q is their mean; the target is R + D theta(s'_m, a*)
  (``qlearn.core.quantile``); loss and error are the quantile Huber loss.
* ``ImplicitQuantileHead`` (IQN, Dabney et al. 2018): the same with fractions the network
  takes as input: N sampled for the online side, N' for the target, K (distorted by the
  risk measure) for acting and the double-Q selection, the K midpoints for greedy
  evaluation.

DQN (``qlearn.agents.dqn``) composes a head with double Q (which network selects the
bootstrap action: the agent's choice), n-step windows, prioritised replay and dueling
(the network's). Every array function is of traced floats; counts are static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qlearn.core import distributional as categorical
from qlearn.core import losses, multistep, quantile, targets

# The purposes a head's fractions are drawn for (``fractions``).
ACT, ONLINE, TARGET, SELECT, GREEDY = "act", "online", "target", "select", "greedy"


def _unflatten(x, n: int):
    """[B * n, ...] -> [B, n, ...]."""
    return x.reshape((-1, n) + x.shape[1:])


def _taken(out, actions):
    """The outputs of the taken actions: out [B, A, K], actions [B] -> [B, K]."""
    return jnp.take_along_axis(out, actions[:, None, None], axis=1)[:, 0]


def _weighted_mean(errors, weights):
    """The batch's mean error, weighted by prioritised replay's importance weights (None:
    uniform)."""
    weights = 1.0 if weights is None else weights
    return jnp.mean(weights * errors)


class ScalarHead:
    """Q-values straight from the network."""

    size = 1  # outputs per action
    sampled = False  # the network takes no fractions

    def fractions(self, key, batch: int, purpose: str, hyperparams=None):
        return None

    def q_values(self, out, hyperparams=None):
        """out [B, A] -> Q [B, A]."""
        return out

    def targets(self, batch, continues, out_t, q_t, pi_t, hyperparams, correction: str):
        """The (corrected) n-step targets [B] of windows [B, n] (``multistep
        .corrected_return``); q_t, pi_t [B * n, A] at the next states."""
        n = batch.reward.shape[1]
        # The action taken at s'_k is a_{k+1}; the last step has none (its trace is unused).
        actions_next = jnp.concatenate(
            [batch.action[:, 1:], jnp.zeros_like(batch.action[:, :1])], axis=1)
        mu_next = jnp.concatenate(
            [batch.action_prob[:, 1:], jnp.ones_like(batch.action_prob[:, :1])], axis=1)

        def one(r, discount, q, pi, a, mu, cont):
            return multistep.corrected_return(correction, r, discount, q, pi, a, mu, cont,
                                              hyperparams["td_lambda"],
                                              hyperparams["max_importance_ratio"])

        return jax.vmap(one)(batch.reward, batch.discount, _unflatten(q_t, n),
                             _unflatten(pi_t, n), actions_next, mu_next, continues)

    def loss(self, out, actions, y, fractions, hyperparams, loss_kind: str, weights):
        """(mean TD loss, TD errors [B]) of Q(s, a) = out[b, a] against targets y [B]."""
        td = jax.vmap(targets.td_error)(out, actions, y)
        return losses.td_loss(td, loss_kind, weights), td

    def target_means(self, y, hyperparams=None):
        """The means [B] of the targets y: the targets themselves."""
        return y

    def abs_td(self, out, actions, y, hyperparams=None):
        """|E[target] - Q(s, a)| [B]: the size of the TD error of the taken actions."""
        q = jnp.take_along_axis(self.q_values(out, hyperparams), actions[:, None], axis=-1)
        return jnp.abs(self.target_means(y, hyperparams) - q[:, 0])


class CategoricalHead(ScalarHead):
    """C51's logits on ``num_atoms`` atoms spanning [v_min, v_max] (traced when the
    hyperparameters are given, else the config's numbers)."""

    def __init__(self, num_atoms: int, v_min: float, v_max: float):
        self.size, self._v_min, self._v_max = num_atoms, v_min, v_max

    def atoms(self, hyperparams=None):
        """The support [K]."""
        if hyperparams is None:
            return categorical.support(self._v_min, self._v_max, self.size)
        return categorical.support(hyperparams["v_min"], hyperparams["v_max"], self.size)

    def q_values(self, out, hyperparams=None):
        """logits [B, A, K] -> the distributions' means [B, A]."""
        return categorical.expected_values(out, self.atoms(hyperparams))

    def targets(self, batch, continues, out_t, q_t, pi_t, hyperparams, correction: str):
        """Projected target distributions [B, K] of the bootstrap mixture
        sum_a pi(a) p(s', a) (``distributional.n_step_target``)."""
        n = batch.reward.shape[1]
        probs_t = jnp.einsum("ba,bak->bk", pi_t, jax.nn.softmax(out_t, axis=-1))
        return jax.vmap(categorical.n_step_target, in_axes=(0, 0, 0, 0, None))(
            batch.reward, batch.discount, _unflatten(probs_t, n), continues,
            self.atoms(hyperparams))

    def loss(self, out, actions, y, fractions, hyperparams, loss_kind: str, weights):
        """(mean weighted cross-entropy, cross-entropies [B]) of the taken actions'
        logits against the target distributions y [B, K]."""
        errors = categorical.cross_entropy(y, _taken(out, actions))
        return _weighted_mean(errors, weights), errors

    def target_means(self, y, hyperparams=None):
        """The means [B] of the target distributions y [B, K] on the support."""
        return jnp.sum(y * self.atoms(hyperparams), axis=-1)


class QuantileHead(ScalarHead):
    """QR-DQN's ``num_quantiles`` quantile values per action at the fixed midpoints."""

    def __init__(self, num_quantiles: int):
        self.size = num_quantiles

    def q_values(self, out, hyperparams=None):
        """quantiles [B, A, N] -> their mean [B, A]."""
        return quantile.quantile_q_values(out)

    def _fractions_of(self, fractions, batch: int):
        """The loss's online fractions [B, N]: the midpoints for QR-DQN."""
        return jnp.broadcast_to(quantile.midpoints(self.size), (batch, self.size))

    def targets(self, batch, continues, out_t, q_t, pi_t, hyperparams, correction: str):
        """Target quantiles [B, N'] R + D theta(s'_m) of the target policy's action
        (``quantile.n_step_target``); pi_t is greedy (target_epsilon 0 is enforced)."""
        n = batch.reward.shape[1]
        quantiles_t = jnp.einsum("ba,ban->bn", pi_t, out_t)
        return jax.vmap(quantile.n_step_target)(batch.reward, batch.discount,
                                                _unflatten(quantiles_t, n), continues)

    def loss(self, out, actions, y, fractions, hyperparams, loss_kind: str, weights):
        """(mean weighted quantile Huber loss, per-window losses [B]) of the taken
        actions' quantiles [B, N] against the target quantiles y [B, N']."""
        taken = _taken(out, actions)
        taus = self._fractions_of(fractions, taken.shape[0])
        errors = quantile.quantile_huber_losses(taken, y, taus, hyperparams["kappa"])
        return _weighted_mean(errors, weights), errors

    def target_means(self, y, hyperparams=None):
        """The means [B] of the target quantiles y [B, N']."""
        return jnp.mean(y, axis=-1)


class ImplicitQuantileHead(QuantileHead):
    """IQN: the network takes fractions [B, M] and returns quantiles [B, A, M]."""

    sampled = True

    def __init__(self, num_online: int, num_target: int, num_acting: int, risk: str,
                 risk_eta: float):
        self.size = 1  # one output per action and fraction
        self.counts = {ONLINE: num_online, TARGET: num_target, ACT: num_acting,
                       SELECT: num_acting, GREEDY: num_acting}
        self.risk, self._risk_eta = risk, risk_eta

    def fractions(self, key, batch: int, purpose: str, hyperparams=None):
        """Fractions [batch, M] for ``purpose``: M = N (online), N' (target) or K
        (acting, selection, greedy), uniform from ``key`` (None, and always for greedy:
        the M midpoints); acting's are distorted by the risk measure."""
        count = self.counts[purpose]
        if key is None or purpose == GREEDY:
            taus = jnp.broadcast_to(quantile.midpoints(count), (batch, count))
        else:
            taus = jax.random.uniform(key, (batch, count))
        if purpose in (ACT, GREEDY):
            eta = self._risk_eta if hyperparams is None else hyperparams["risk_eta"]
            taus = quantile.distort(taus, self.risk, eta)
        return taus

    def _fractions_of(self, fractions, batch: int):
        return fractions


def make(config) -> ScalarHead:
    """The head of a value-based config, by its ``value_head``."""
    kind = config.value_head
    if kind == "categorical":
        return CategoricalHead(config.num_atoms, config.v_min, config.v_max)
    if kind == "quantile":
        return QuantileHead(config.num_quantiles)
    if kind == "implicit_quantile":
        return ImplicitQuantileHead(config.num_tau_samples, config.num_tau_prime_samples,
                                    config.num_quantile_samples, config.risk, config.risk_eta)
    return ScalarHead()
