"""The cross-entropy method (Rubinstein 1999) for maximising a score over a box of actions.

QT-Opt (Kalashnikov et al. 2018) uses it to approximate argmax_a Q(s, a) over continuous
actions, both to act and to compute TD targets. Each iteration, for every state of the
batch independently:

    a_i ~ N(mean, diag(std^2)), clipped to [low, high]      i = 1..num_samples
    elites = the num_elites samples of highest score(a_i)
    mean, std <- the mean and standard deviation of the elites

Samples are clipped into the box before they are scored, so every scored and every
returned action lies inside the bounds, and the refitted mean (an average of points in
the box) does too. The result is the best sample scored over all iterations, so its score
never decreases from one iteration to the next.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class CEMResult:
    """What ``cem_maximize`` returns (B = batch of states, D = action dimensions).

    Attributes:
      action: [B, D] best sample found.
      score: [B] its score.
      mean: [B, D] mean of the final sampling distribution.
      std: [B, D] its standard deviation.
      elite_score: [num_iterations, B] mean score of each iteration's elites.
    """

    action: jax.Array
    score: jax.Array
    mean: jax.Array
    std: jax.Array
    elite_score: jax.Array


def cem_maximize(score_fn: Callable[[jax.Array], jax.Array], key, low, high, init_mean,
                 init_std, num_samples: int, num_elites: int,
                 num_iterations: int) -> CEMResult:
    """Maximise ``score_fn`` over the box [low, high] for a batch of states at once.

    Args:
      score_fn: actions [B, num_samples, D] -> scores [B, num_samples] (row b scores
        state b's samples).
      key: PRNG key.
      low: [D] (or broadcastable) lower action bounds.
      high: [D] (or broadcastable) upper action bounds.
      init_mean: [B, D] mean of the initial sampling distribution (traced).
      init_std: [B, D] its standard deviation (>= 0; traced).
      num_samples: samples per state per iteration (static, >= num_elites).
      num_elites: samples refitted to (static, >= 1).
      num_iterations: sampling rounds (static, >= 1).
    Returns:
      CEMResult.
    """
    low = jnp.asarray(low, jnp.float32)
    high = jnp.asarray(high, jnp.float32)
    mean = jnp.clip(jnp.asarray(init_mean, jnp.float32), low, high)
    std = jnp.asarray(init_std, jnp.float32) * jnp.ones_like(mean)
    batch = mean.shape[0]

    def iteration(carry, iteration_key):
        mean, std, best_action, best_score = carry
        noise = jax.random.normal(iteration_key, (batch, num_samples) + mean.shape[1:])
        samples = jnp.clip(mean[:, None] + std[:, None] * noise, low, high)
        scores = score_fn(samples)
        elite_scores, elite_index = jax.lax.top_k(scores, num_elites)
        elites = jnp.take_along_axis(samples, elite_index[..., None], axis=1)
        improved = elite_scores[:, 0] > best_score
        best_action = jnp.where(improved[:, None], elites[:, 0], best_action)
        best_score = jnp.where(improved, elite_scores[:, 0], best_score)
        new = (jnp.mean(elites, axis=1), jnp.std(elites, axis=1), best_action, best_score)
        return new, jnp.mean(elite_scores, axis=1)

    start = (mean, std, mean, jnp.full((batch,), -jnp.inf, jnp.float32))
    (mean, std, action, score), elite_score = jax.lax.scan(
        iteration, start, jax.random.split(key, num_iterations))
    return CEMResult(action, score, mean, std, elite_score)
