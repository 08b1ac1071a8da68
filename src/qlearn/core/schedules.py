"""Schedules indexed by environment steps.

The values (start, end) may be traced arrays, so a sweep over them is a vmap; only the
duration, a count of env steps, is static. Hand-written rather than Optax's because
``optax.exponential_decay`` branches in Python on its float arguments, which breaks when
they are traced.
"""

from __future__ import annotations

import jax.numpy as jnp

from qlearn.core.choices import SCHEDULES



def constant(value):
    """f(step) = value."""
    return lambda step: jnp.asarray(value, jnp.float32) + 0.0 * step


def linear(start, end, duration: int):
    """f(step) = start + (end - start) * min(step / duration, 1). duration in env steps (> 0)."""

    def schedule(step):
        frac = jnp.clip(jnp.asarray(step, jnp.float32) / duration, 0.0, 1.0)
        return start + (end - start) * frac

    return schedule


def exponential(start, end, duration: int):
    """f(step) = start * (end / start) ** min(step / duration, 1): geometric decay from start
    to end over ``duration`` env steps, then constant. Needs start, end > 0."""

    def schedule(step):
        frac = jnp.clip(jnp.asarray(step, jnp.float32) / duration, 0.0, 1.0)
        return start * jnp.power(end / start, frac)

    return schedule


def make_schedule(kind: str, start, end, duration: int):
    """Build a schedule by name: "constant" (start), "linear" or "exponential"."""
    if kind == "constant":
        return constant(start)
    if kind == "linear":
        return linear(start, end, duration)
    if kind == "exponential":
        return exponential(start, end, duration)
    raise ValueError(f"schedule: {kind!r} is not one of {SCHEDULES}")
