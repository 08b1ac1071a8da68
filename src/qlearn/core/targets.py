"""One-step TD targets for a single, unbatched transition.

Every function returns the bootstrapped target y_t for Q(s_{t-1}, a_{t-1}); gradients are
stopped through it, so ``y - q_tm1[a_tm1]`` is the TD error to minimise. ``discount_t`` is
0 at a true termination and gamma otherwise (a time-limit truncation keeps gamma, so the
target bootstraps from the pre-reset next observation). Batch with ``jax.vmap``.
Tables and networks share these functions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def q_learning_target(r_t, discount_t, q_t):
    """Q-learning (Watkins 1989): y = r_t + discount_t * max_a q_t[a].

    Args:
      r_t: scalar reward.
      discount_t: scalar discount (0 at termination).
      q_t: [num_actions] values of the next state.
    Returns:
      scalar target.
    """
    return jax.lax.stop_gradient(r_t + discount_t * jnp.max(q_t))


def sarsa_target(r_t, discount_t, q_t, a_t):
    """SARSA (Rummery & Niranjan 1994): y = r_t + discount_t * q_t[a_t].

    Args:
      r_t: scalar reward.
      discount_t: scalar discount.
      q_t: [num_actions] values of the next state.
      a_t: integer next action actually taken.
    Returns:
      scalar target.
    """
    return jax.lax.stop_gradient(r_t + discount_t * q_t[a_t])


def expected_sarsa_target(r_t, discount_t, q_t, probs_t):
    """Expected SARSA (van Seijen et al. 2009): y = r_t + discount_t * sum_a pi(a|s_t) q_t[a].

    Args:
      r_t: scalar reward.
      discount_t: scalar discount.
      q_t: [num_actions] values of the next state.
      probs_t: [num_actions] next-action probabilities under the target policy.
    Returns:
      scalar target.
    """
    return jax.lax.stop_gradient(r_t + discount_t * jnp.dot(probs_t, q_t))


def double_q_learning_target(r_t, discount_t, q_t_value, q_t_selector):
    """Double Q-learning (van Hasselt 2010; 2016): y = r_t + discount_t * q_value[argmax q_selector].

    One set of values selects the greedy next action, the other evaluates it. In Double
    DQN the online network selects and the target network evaluates.

    Args:
      r_t: scalar reward.
      discount_t: scalar discount.
      q_t_value: [num_actions] values that evaluate the selected action.
      q_t_selector: [num_actions] values whose argmax selects the action.
    Returns:
      scalar target.
    """
    a_star = jnp.argmax(q_t_selector)
    return jax.lax.stop_gradient(r_t + discount_t * q_t_value[a_star])


def td_error(q_tm1, a_tm1, target):
    """TD error y - Q(s_{t-1}, a_{t-1}) for one transition.

    Args:
      q_tm1: [num_actions] values of the state the action was taken in.
      a_tm1: integer action taken.
      target: scalar target from one of the functions above.
    Returns:
      scalar TD error (differentiable in q_tm1 only).
    """
    return target - q_tm1[a_tm1]


def clipped_double_q_target(r_t, discount_t, q_t_1, q_t_2):
    """Clipped double Q-learning (Fujimoto et al. 2018; QT-Opt, Kalashnikov et al. 2018):
    y = r_t + discount_t * min(q_t_1, q_t_2).

    Two target critics evaluate the same next action (QT-Opt: the CEM argmax of the
    first); taking the smaller counters the over-estimation of the max.

    Args:
      r_t: scalar reward.
      discount_t: scalar discount (0 at termination).
      q_t_1: scalar value of the next state and action under the first critic.
      q_t_2: the same under the second critic.
    Returns:
      scalar target.
    """
    return jax.lax.stop_gradient(r_t + discount_t * jnp.minimum(q_t_1, q_t_2))
