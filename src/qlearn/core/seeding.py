"""Per-seed PRNG keys, and how JAX's threefry generator is compiled for the CPU."""

from __future__ import annotations

import jax


def seed_keys(seed: int, num_seeds: int):
    """One distinct key per seed: the splits of PRNGKey(seed). Returns [num_seeds, 2]."""
    return jax.random.split(jax.random.PRNGKey(seed), num_seeds)


def straight_line_threefry_on_cpu() -> bool:
    """Compile threefry2x32 on the CPU as straight-line code, as JAX does on GPUs.

    On the CPU JAX lowers each threefry call (every split and every draw) to a while loop
    of 5 trips, which saves compile time on large programs; XLA's CPU runtime then pays a
    nested loop execution per call, and a training iteration makes a dozen such calls
    (the CleanRL-settings CartPole run, 1 seed: 22 while loops in the compiled chunk,
    most of them threefry's). The straight-line form is JAX's own lowering for the other
    platforms and computes the same bits. It replaces the CPU lowering for the whole
    process (programs lowered afterwards). The rule lives in a private JAX module that
    has moved between versions; where neither known place has it, nothing changes.

    Returns whether the straight-line rule is registered.
    """
    try:
        from jax.extend.random import threefry2x32_p
        from jax.interpreters import mlir

        try:
            from jax._src.random import threefry2x32 as rules  # newer jax
        except ImportError:
            from jax._src import prng as rules  # older jax
        rule = rules._threefry2x32_lowering_rule
    except (ImportError, AttributeError):
        return False
    mlir.register_lowering(threefry2x32_p, rule, platform="cpu")
    return True


STRAIGHT_LINE_THREEFRY = straight_line_threefry_on_cpu()
