"""Multi-step returns for one unbatched window of transitions, with off-policy corrections.

One recursion serves every variant. For a window of n transitions k = 0 .. n-1, each
(s_k, a_k, r_k, discount_k, s'_k), the target for Q(s_0, a_0) is G_0 of

    G_k = r_k + discount_k * (v_k + continues_k * c_k * (G_{k+1} - b_k)),

read backwards from the last step, where
  v_k   = sum_a pi(a | s'_k) Q(s'_k, a) = E_pi Q(s'_k, .), the bootstrap value of the next
          state under the TARGET policy pi (for every variant, Peng's included). It is
          max_a Q(s'_k, a) only when pi is greedy with respect to the same Q (qlearn's DQN:
          ``target_epsilon`` = 0 and no double_q); with double_q it is
          Q_target(s'_k, argmax_a Q_online(s'_k, a)), and with ``target_epsilon`` = eps > 0
          it is (1 - eps) Q(s'_k, a*) + eps/(|A| - 1) sum_{a != a*} Q(s'_k, a);
  b_k   = the baseline subtracted from the continued return: Q(s'_k, a_{k+1}) for the
          off-policy corrections (the control variate of Munos et al. 2016's general
          operator), or v_k for the lambda-returns (then
          G_k = r_k + discount_k ((1 - c_k) v_k + c_k G_{k+1}));
  c_k   = the trace coefficient for going on from step k to step k+1;
  continues_k = step k+1 belongs to the same episode and is in the window (False at the
          last step, after an episode end, and where the data ran out).

A termination has discount_k = 0, so the target stops at r_k. A time-limit truncation
keeps discount_k = gamma but ``continues_k`` = False, so the target bootstraps from v_k,
the value of the PRE-reset observation s'_k. With n = 1, or every c_k = 0, each variant
is the one-step target r_0 + discount_0 * v_0 (an expected-SARSA target under pi).

With b_k = Q(s'_k, a_{k+1}) the recursion unrolls to the general operator of Munos et
al. 2016 (with Q(s_0, a_0) cancelled),

    G_0 = r_0 + discount_0 v_0
          + sum_{t>=1} (prod_{j<t} discount_j c_j) (r_t + discount_t v_t - Q(s'_{t-1}, a_t)),

summed while the window continues. Trace coefficients for the target policy pi and the
behaviour policy mu that chose a_{k+1} (``trace_coefficients``), with
rho_{k+1} = pi(a_{k+1} | s'_k) / max(mu(a_{k+1} | s'_k), tiny), tiny = float32's smallest
normal number (about 1.18e-38):
  importance_sampling  c = lambda * rho, optionally truncated at ``max_ratio``. This is
                       the per-decision importance-sampling return WITH control variates,
                       G_k = r_k + discount_k (v_k + lambda rho_{k+1} (G_{k+1} - Q(s'_k, a_{k+1}))):
                       with lambda = 1, Sutton & Barto (2nd ed., 2018) eq. 7.14; for
                       lambda < 1, Munos et al. 2016's operator with c = lambda pi/mu. It is
                       NOT the plain per-decision estimator of Precup et al. 2000, which
                       weights the return without the baseline terms.
  tree_backup          c = lambda * pi(a_{k+1} | s'_k): TB(lambda) (Precup et al. 2000;
                       Munos et al. 2016). With lambda = 1 it is the n-step tree-backup
                       return of Sutton & Barto (2nd ed., section 7.5),
                       G_k = r_k + discount_k (sum_{a != a_{k+1}} pi(a) Q(s'_k, a)
                       + pi(a_{k+1}) G_{k+1}).
  retrace              c = lambda * min(1, rho) (Munos et al. 2016)
  watkins_q_lambda     c = lambda * [a_{k+1} greedy] (Watkins 1989): the trace is cut at the
                       first action that is not the target policy's greedy action, i.e.
                       not argmax_a pi(a | s'_k), ties broken towards the lowest index as
                       pi itself breaks them (``qlearn.core.exploration``). An action that
                       ties for max Q but is not the lowest-index maximiser therefore cuts
                       the trace; Sutton & Barto (1998, section 7.6) count any maximising
                       action as greedy. qlearn keeps the lowest-index rule so that the trace
                       follows the same policy pi that v_k is taken under: with a greedy pi,
                       watkins_q_lambda, tree_backup and retrace stay one target for ties too
                       (pi gives the tied action probability 0). The two rules differ only on
                       exact ties of Q.
and, with b_k = v_k (``lambda_return``):
  none                 c = 1: the uncorrected n-step return sum_k gamma^k r_k + gamma^n v
                       (Rainbow; Hessel et al. 2018)
  peng_q_lambda        c = lambda: G_k = r_k + discount_k ((1 - lambda) v_k + lambda G_{k+1})
                       with v_k = E_pi Q(s'_k, .) as above (Peng & Williams 1996 use
                       max_a Q(s'_k, a), which is this target when pi is greedy).
The floor ``tiny`` (``jnp.finfo(jnp.float32).tiny`` = 2^-126, about 1.18e-38) keeps rho
finite where a recorded mu is 0, which a behaviour policy cannot give the action it took:
there rho = pi / tiny (huge but finite, so retrace's c is lambda where pi > 0, and
importance_sampling's is huge unless ``max_ratio`` truncates it), and rho = 0, not NaN,
where pi is 0 too. For every mu >= tiny the floor changes nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qlearn.core.choices import CORRECTIONS

# Corrections whose continued return subtracts Q(s'_k, a_{k+1}) rather than v_k.
CONTROL_VARIATE = ("importance_sampling", "tree_backup", "retrace", "watkins_q_lambda")


def general_return(r_t, discount_t, v_t, baseline_t, c_t, continues_t):
    """G_0 of the recursion in the module docstring, for one window.

    Args:
      r_t: [n] rewards r_k.
      discount_t: [n] discounts (0 at a termination, gamma otherwise).
      v_t: [n] bootstrap values v_k of the next states s'_k.
      baseline_t: [n] baselines b_k (Q(s'_k, a_{k+1}) or v_k); entry n-1 is unused.
      c_t: [n] trace coefficients for continuing past step k; entry n-1 is unused.
      continues_t: [n] bool, whether step k+1 continues step k's episode in the window.
    Returns:
      scalar target G_0 (gradients stopped).
    """
    return _recursion(r_t, discount_t, v_t, baseline_t, c_t, continues_t, every_step=False)


def general_returns(r_t, discount_t, v_t, baseline_t, c_t, continues_t):
    """G_k for every k of the same recursion: the target of every step of a sequence
    (a rollout of one env, as PQN's), each cut where ``continues_t`` is False and at the
    sequence's end. Args as ``general_return``. Returns [n] (gradients stopped)."""
    return _recursion(r_t, discount_t, v_t, baseline_t, c_t, continues_t, every_step=True)


def _recursion(r_t, discount_t, v_t, baseline_t, c_t, continues_t, every_step: bool):
    """The backward scan G_k = r_k + discount_k (v_k + continues_k c_k (G_{k+1} - b_k))."""
    continues_t = continues_t.at[-1].set(False)

    def backward(g_next, step):
        r, discount, v, baseline, c, continues = step
        g = r + discount * (v + jnp.where(continues, c * (g_next - baseline), 0.0))
        return g, (g if every_step else None)

    g, every = jax.lax.scan(backward, jnp.zeros((), jnp.result_type(r_t, v_t)),
                            (r_t, discount_t, v_t, baseline_t, c_t, continues_t), reverse=True)
    return jax.lax.stop_gradient(every if every_step else g)


def n_step_return(r_t, discount_t, v_t, continues_t):
    """Uncorrected n-step return: sum_{k<n} (prod_{j<k} discount_j) r_k + (prod discount) v_{n-1}.

    The window stops early at an episode end (bootstrapping from v there unless the
    episode terminated). Args as ``general_return``.
    """
    return lambda_return(r_t, discount_t, v_t, jnp.ones_like(v_t), continues_t)


def lambda_return(r_t, discount_t, v_t, lambda_t, continues_t):
    """Truncated lambda-return: G_k = r_k + discount_k ((1 - lambda) v_k + lambda G_{k+1}).

    Args as ``general_return``; lambda_t: [n] (or scalar) lambda in [0, 1].
    """
    lambda_t = jnp.broadcast_to(lambda_t, jnp.shape(v_t))
    return general_return(r_t, discount_t, v_t, v_t, lambda_t, continues_t)


def lambda_returns(r_t, discount_t, v_t, lambda_t, continues_t):
    """The lambda-return of every step, G_k = r_k + discount_k ((1 - lambda) v_k +
    lambda G_{k+1}), cut to G_k = r_k + discount_k v_k where the episode or the sequence
    ends: with a greedy v_k = max_a Q(s'_k, a) this is Peng's Q(lambda) (Peng & Williams
    1996), PQN's targets. Args as ``general_return``. Returns [n]."""
    lambda_t = jnp.broadcast_to(lambda_t, jnp.shape(v_t))
    return general_returns(r_t, discount_t, v_t, v_t, lambda_t, continues_t)


def trace_coefficients(correction: str, lambda_, pi_taken, mu_taken, greedy_taken,
                       max_ratio=jnp.inf):
    """Trace coefficients c_k for continuing with the action a_{k+1} taken after step k.

    With rho = pi_taken / max(mu_taken, tiny), tiny = ``jnp.finfo(jnp.float32).tiny``
    (about 1.18e-38; see the module docstring):
      none: 1;  importance_sampling: lambda min(rho, max_ratio);  tree_backup: lambda pi;
      retrace: lambda min(1, rho);  peng_q_lambda: lambda;
      watkins_q_lambda: lambda [a_{k+1} is pi's lowest-index argmax].

    Args:
      correction: one of CORRECTIONS.
      lambda_: scalar lambda in [0, 1] (unused by "none").
      pi_taken: [n] target-policy probabilities pi(a_{k+1} | s_{k+1}).
      mu_taken: [n] behaviour probabilities mu(a_{k+1} | s_{k+1}) recorded when acting.
      greedy_taken: [n] bool, a_{k+1} is the target policy's greedy action (used by
        "watkins_q_lambda"; ``corrected_return`` passes a_{k+1} == argmax pi, ties to the
        lowest index).
      max_ratio: truncation of the importance ratio for "importance_sampling" (inf: none).
    Returns:
      [n] coefficients c_k.
    """
    ratio = pi_taken / jnp.maximum(mu_taken, jnp.finfo(jnp.float32).tiny)
    if correction == "none":
        return jnp.ones_like(pi_taken)
    if correction == "importance_sampling":
        return lambda_ * jnp.minimum(ratio, max_ratio)
    if correction == "tree_backup":
        return lambda_ * pi_taken
    if correction == "retrace":
        return lambda_ * jnp.minimum(1.0, ratio)
    if correction == "peng_q_lambda":
        return jnp.full_like(pi_taken, lambda_)
    if correction == "watkins_q_lambda":
        return lambda_ * greedy_taken.astype(pi_taken.dtype)
    raise ValueError(f"unknown correction {correction!r}; allowed: {', '.join(CORRECTIONS)}")


def corrected_return(correction: str, r_t, discount_t, q_t, pi_t, actions_next, mu_next,
                     continues_t, lambda_, max_ratio=jnp.inf):
    """Multi-step target for Q(s_0, a_0) from a window, with the chosen correction.

    G_0 of G_k = r_k + discount_k (v_k + continues_k c_k (G_{k+1} - b_k)), with
    v_k = sum_a pi_t[k, a] q_t[k, a] (the target policy's expected value, not max_a q_t
    unless pi_t is greedy on q_t), b_k = q_t[k, a_{k+1}] for the CONTROL_VARIATE
    corrections and v_k otherwise, and c_k from ``trace_coefficients``; a_{k+1} counts as
    greedy (watkins_q_lambda) when it is argmax pi_t[k] (lowest index on ties).

    Args:
      correction: one of CORRECTIONS.
      r_t: [n] rewards.
      discount_t: [n] discounts (0 at a termination, gamma otherwise).
      q_t: [n, num_actions] values Q(s'_k, .) of the next states (target network).
      pi_t: [n, num_actions] target-policy probabilities at the next states.
      actions_next: [n] int, a_{k+1}, the action taken at s'_k (entry n-1 unused).
      mu_next: [n] behaviour probabilities of a_{k+1} (entry n-1 unused).
      continues_t: [n] bool, see ``general_return``.
      lambda_: scalar lambda in [0, 1].
      max_ratio: importance-ratio truncation for "importance_sampling".
    Returns:
      scalar target (gradients stopped).
    """
    v_t = jnp.sum(pi_t * q_t, axis=-1)
    taken = actions_next[:, None]
    q_taken = jnp.take_along_axis(q_t, taken, axis=-1)[:, 0]
    pi_taken = jnp.take_along_axis(pi_t, taken, axis=-1)[:, 0]
    greedy_taken = actions_next == jnp.argmax(pi_t, axis=-1)
    c_t = trace_coefficients(correction, lambda_, pi_taken, mu_next, greedy_taken, max_ratio)
    baseline_t = q_taken if correction in CONTROL_VARIATE else v_t
    return general_return(r_t, discount_t, v_t, baseline_t, c_t, continues_t)


def bootstrap_terms(r_t, discount_t, continues_t):
    """The terms of an uncorrected n-step target R + D v(s'_m) of one window, for targets
    whose bootstrap value is not a scalar (C51's distribution, QR-DQN's quantiles).

    Args:
      r_t: [n] rewards r_k.
      discount_t: [n] discounts (0 at a termination, gamma otherwise).
      continues_t: [n] bool, step k+1 continues step k's episode in the window.
    Returns:
      (R, D, m): R = sum_{k<=m} (prod_{l<k} discount_l) r_k and D = prod_{k<=m}
      discount_k (``n_step_return`` with values 0 and 1), and m, the step the window
      bootstraps at: the first whose successor is not in the window (the last at most).
    """
    n = r_t.shape[0]
    reward_sum = n_step_return(r_t, discount_t, jnp.zeros((n,)), continues_t)
    discount = n_step_return(jnp.zeros((n,)), discount_t, jnp.ones((n,)), continues_t)
    stops = jnp.logical_not(continues_t).at[-1].set(True)
    return reward_sum, discount, jnp.argmax(stops)
