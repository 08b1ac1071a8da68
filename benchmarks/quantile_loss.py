"""The quantile Huber loss's cost per update: its value and gradient for one batch of a
MinAtar preset (3 seeds vmapped, batch 32), in milliseconds, for

* ``rlax``: rlax's ``quantile_regression_loss`` vmapped over the batch, differentiated
  by JAX (the baseline: what the loss costs written the usual way);
* ``one_block``: qlearn's ``quantile_huber_loss`` vmapped over the batch, the layout
  ``quantile_huber_losses`` takes off a CPU;
* ``per_example``: ``quantile_huber_losses`` as it runs here (one example at a time on
  a CPU).

    python benchmarks/quantile_loss.py                  # QR-DQN's 200 x 200 and IQN's 64 x 64
    python benchmarks/quantile_loss.py --sizes 200 --reps 50

Prints one JSON line per size (N quantiles against N target samples) with each layout's
milliseconds and the ratio of rlax's to ``per_example``'s. A one-core figure wants
``taskset -c 0`` and ``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false``, as the suite's
workers run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from qlearn.core import quantile

SEEDS, BATCH = 3, 32


def layouts():
    """name -> per-example losses [B] of (pred [B, N], target [B, N'], taus [B, N])."""
    import rlax

    def theirs(pred, target, taus):
        return jax.vmap(rlax.quantile_regression_loss, in_axes=(0, 0, 0, None))(
            pred, taus, target, 1.0)

    def one_block(pred, target, taus):
        return jax.vmap(quantile.quantile_huber_loss, in_axes=(0, 0, 0, None))(
            pred, target, taus, 1.0)

    def per_example(pred, target, taus):
        return quantile.quantile_huber_losses(pred, target, taus, 1.0)

    return {"rlax": theirs, "one_block": one_block, "per_example": per_example}


def milliseconds(losses, size: int, reps: int) -> float:
    """Mean ms of the jitted value and gradient of the batch's mean loss, per seed vmapped."""
    step = jax.jit(jax.vmap(jax.value_and_grad(lambda p, t, u: jnp.mean(losses(p, t, u)))))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    pred = jax.random.normal(keys[0], (SEEDS, BATCH, size))
    target = jax.random.normal(keys[1], (SEEDS, BATCH, size))
    taus = jnp.broadcast_to(quantile.midpoints(size), (SEEDS, BATCH, size))
    jax.block_until_ready(step(pred, target, taus))  # compile
    start = time.perf_counter()
    for _ in range(reps):
        out = step(pred, target, taus)
    jax.block_until_ready(out)
    return 1e3 * (time.perf_counter() - start) / reps


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="200,64",
                        help="comma-separated quantile counts (N = N')")
    parser.add_argument("--reps", type=int, default=100)
    args = parser.parse_args(argv)
    for size in [int(s) for s in args.sizes.split(",") if s]:
        times = {name: round(milliseconds(fn, size, args.reps), 3)
                 for name, fn in layouts().items()}
        print(json.dumps({"quantiles": size, "seeds": SEEDS, "batch": BATCH,
                          "backend": jax.default_backend(), "ms": times,
                          "rlax_over_per_example": round(times["rlax"] / times["per_example"],
                                                         1)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
