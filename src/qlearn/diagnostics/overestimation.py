"""Over-estimation: the network's Q(s_t, a_t) against the discounted return really received.

van Hasselt et al. (2016) compare the value estimates of DQN and Double DQN with the
discounted return of the greedy policy. Here, during a greedy evaluation, every visited
state's estimate Q(s_t, a_t) is set against the Monte Carlo return
G_t = sum_k gamma^k r_{t+k} from there to the end of its episode.

Episodes cut by the time limit have no return beyond the cut, so G_t there is too low.
A state of such an episode counts only if the missing tail cannot weigh much: if
gamma^(steps left before the cut) <= ``tail_weight`` (default 0.01, i.e. the unseen part
weighs at most 1% of the return's possible scale). States of episodes that terminated
always count. With gamma = 1 no state of a truncated episode counts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

TAIL_WEIGHT = 0.01


def discounted_returns(rewards, alive, gamma):
    """G_t = r_t + gamma * G_{t+1} within each episode (zero where not alive).

    Args:
      rewards: [T, n] rewards of n parallel episodes.
      alive: [T, n] True while the episode is running at step t.
      gamma: scalar discount.
    Returns:
      [T, n] returns.
    """
    def back(following, inputs):
        reward, live = inputs
        value = jnp.where(live, reward + gamma * following, 0.0)
        return value, value

    _, returns = jax.lax.scan(back, jnp.zeros(rewards.shape[1], rewards.dtype),
                              (rewards, alive), reverse=True)
    return returns


def overestimation(q_taken, rewards, alive, truncated, gamma, tail_weight=TAIL_WEIGHT):
    """Mean estimate, mean true return and their gap, over all counted states and at the start.

    Args:
      q_taken: [T, n] Q(s_t, a_t) of the action taken at each step.
      rewards: [T, n] rewards.
      alive: [T, n] True while each episode runs (a prefix of every column).
      truncated: [n] True where the episode was cut by the time limit.
      gamma: scalar discount.
      tail_weight: see the module docstring.
    Returns:
      dict of scalars: q_estimate, true_return, overestimation (= q_estimate -
      true_return) over counted states; start_q, start_return, start_overestimation over
      the episodes' first states that count. NaN where no state counts.
    """
    returns = discounted_returns(rewards, alive, gamma)
    lengths = jnp.sum(alive, axis=0)  # [n]
    steps_left = lengths[None, :] - jnp.arange(rewards.shape[0])[:, None]  # [T, n]
    tail_ok = jnp.power(gamma, steps_left.astype(rewards.dtype)) <= tail_weight
    counted = alive & (~truncated[None, :] | tail_ok)

    def masked_mean(values, mask):
        total = jnp.sum(jnp.where(mask, values, 0.0))
        count = jnp.sum(mask)
        return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)

    q_estimate = masked_mean(q_taken, counted)
    true_return = masked_mean(returns, counted)
    start_q = masked_mean(q_taken[0], counted[0])
    start_return = masked_mean(returns[0], counted[0])
    return {"q_estimate": q_estimate, "true_return": true_return,
            "overestimation": q_estimate - true_return, "start_q": start_q,
            "start_return": start_return, "start_overestimation": start_q - start_return}
