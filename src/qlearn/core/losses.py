"""Losses on TD errors."""

from __future__ import annotations

import jax.numpy as jnp

from qlearn.core.choices import LOSSES



def squared_loss(x):
    """0.5 * x^2 (its gradient is x)."""
    return 0.5 * jnp.square(x)


def huber_loss(x, delta: float = 1.0):
    """Huber (1964): 0.5 x^2 for |x| <= delta, delta * (|x| - 0.5 delta) beyond.

    Equal to ``squared_loss`` inside [-delta, delta]; its gradient is clipped to +-delta
    outside, as in the DQN paper's error clipping (Mnih et al. 2015).
    """
    abs_x = jnp.abs(x)
    quadratic = jnp.minimum(abs_x, delta)
    linear = abs_x - quadratic
    return 0.5 * jnp.square(quadratic) + delta * linear


def td_loss(td_errors, kind: str = "huber", weights=None):
    """Mean loss over a batch of TD errors, optionally weighted per sample.

    Args:
      td_errors: [batch] TD errors.
      kind: "huber" (delta 1) or "squared".
      weights: optional [batch] per-sample weights (e.g. importance weights).
    Returns:
      scalar mean of weights * loss(td_errors).
    """
    if kind == "huber":
        per_sample = huber_loss(td_errors)
    elif kind == "squared":
        per_sample = squared_loss(td_errors)
    else:
        raise ValueError(f"loss: {kind!r} is not one of {LOSSES}")
    if weights is not None:
        per_sample = weights * per_sample
    return jnp.mean(per_sample)
