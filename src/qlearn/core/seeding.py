"""Per-seed PRNG keys."""

from __future__ import annotations

import jax


def seed_keys(seed: int, num_seeds: int):
    """One distinct key per seed: the splits of PRNGKey(seed). Returns [num_seeds, 2]."""
    return jax.random.split(jax.random.PRNGKey(seed), num_seeds)
