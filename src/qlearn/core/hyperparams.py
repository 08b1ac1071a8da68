"""The float fields of a frozen config as traced arguments.

Only shapes and counts are static in qlearn's compiled programs; every float option
(learning rate, gamma, tau, epsilon, ...) is passed at call time as a dict of float32
scalars, so a vmap over them is a sweep that compiles once.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


def float_fields(config_class) -> tuple[str, ...]:
    """Names of the fields of a dataclass declared ``float``."""
    return tuple(f.name for f in dataclasses.fields(config_class) if f.type in ("float", float))


def traced_floats(config) -> dict[str, jax.Array]:
    """{name: float32 scalar} for every float field of the dataclass instance ``config``
    (rounded by NumPy and then placed on the device: no eager conversion compiles)."""
    return {name: jnp.asarray(np.float32(getattr(config, name)))
            for name in float_fields(type(config))}
