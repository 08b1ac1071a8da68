"""Prioritised replay's cost against the uniform buffer, in one process.

    python benchmarks/replay.py                       # capacities 100k and 1M, batch 32
    python benchmarks/replay.py --capacities 100000 --batch-sizes 32,128 --repeats 200

For each capacity and batch size, times (after compiling) one jitted call of: uniform
window sampling (``uniform.sample_windows``), prioritised sampling
(``prioritized.sample_windows``: stratified sum-tree descents and importance weights),
a priority update of the batch (its sum-tree write, ``prioritized.tree_set``) and an add of 4
transitions to each buffer (adds and updates timed 100 to a call, so a call's copy of the
buffer is shared by 100). MinAtar-sized observations (10x10x4 float32). Prints one
JSON line per case, with microseconds per call and the ratio prioritised / uniform.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from qlearn.replay import prioritized, uniform


def _time(fn, *args, repeats: int) -> float:
    """Microseconds per call of a jitted ``fn`` (compiled first)."""
    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats * 1e6


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--capacities", default="100000,1000000")
    parser.add_argument("--batch-sizes", default="32")
    parser.add_argument("--n-step", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=100)
    args = parser.parse_args()
    obs = jnp.zeros((10, 10, 4), jnp.float32)
    example = uniform.Transition(obs=obs, action=jnp.int32(0), reward=jnp.float32(0),
                                 discount=jnp.float32(0), next_obs=obs,
                                 action_prob=jnp.float32(0), last=jnp.bool_(False))
    batch4 = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 4), example)
    for capacity in [int(c) for c in args.capacities.split(",")]:
        uniform_buffer = uniform.add(uniform.init(example, capacity), batch4)
        uniform_buffer = uniform_buffer.replace(size=jnp.int32(capacity))
        per = prioritized.init(example, capacity, reach=args.n_step - 1)
        per = per.replace(replay=uniform_buffer, tree=prioritized.tree_set(
            per.tree, jnp.arange(capacity), jax.random.uniform(jax.random.PRNGKey(0),
                                                               (capacity,)) + 0.01))
        key = jax.random.PRNGKey(1)
        for batch_size in [int(b) for b in args.batch_sizes.split(",")]:
            sample_u = jax.jit(lambda b, k: uniform.sample_windows(b, k, batch_size,
                                                                   args.n_step, 1))
            sample_p = jax.jit(lambda b, k: prioritized.sample_windows(b, k, batch_size,
                                                                       args.n_step, 1, 0.5))
            inner = 100  # adds and updates per call, so the buffer's copy is amortised

            def loop(step):
                return jax.jit(lambda b, *a: jax.lax.fori_loop(
                    0, inner, lambda i, b: step(b, i, *a), b))

            # the gradient steps carry only the tree through their scan, as here
            update_p = loop(lambda tree, i, idx, p: prioritized.tree_set(
                tree, (idx + i) % capacity, p))
            add_u = loop(lambda b, i, t: uniform.add(b, t))
            add_p = loop(lambda b, i, t: prioritized.add(b, t))
            indices = jnp.arange(batch_size) * 7 % capacity
            priorities = jnp.linspace(0.1, 2.0, batch_size)
            times = {
                "uniform_sample_us": _time(sample_u, uniform_buffer, key, repeats=args.repeats),
                "prioritized_sample_us": _time(sample_p, per, key, repeats=args.repeats),
                "prioritized_update_us": _time(update_p, per.tree, indices, priorities,
                                               repeats=args.repeats) / inner,
                "uniform_add_us": _time(add_u, uniform_buffer, batch4,
                                        repeats=args.repeats) / inner,
                "prioritized_add_us": _time(add_p, per, batch4,
                                            repeats=args.repeats) / inner,
            }
            print(json.dumps({
                "benchmark": "replay", "capacity": capacity, "batch_size": batch_size,
                "n_step": args.n_step, "backend": jax.default_backend(),
                **{k: round(v, 1) for k, v in times.items()},
                "sample_ratio": round(times["prioritized_sample_us"]
                                      / times["uniform_sample_us"], 2),
                "add_ratio": round(times["prioritized_add_us"] / times["uniform_add_us"], 2)}),
                flush=True)


if __name__ == "__main__":
    main()
