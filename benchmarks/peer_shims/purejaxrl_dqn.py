"""Run PureJaxRL's purejaxrl/dqn.py unmodified, timed, and score its final parameters.

Used by ``benchmarks/peers.py`` only. What this runner changes around their file (nothing
inside it):
  * gymnax 1.x's six-value ``step`` is wrapped back to their five values
    (``gymnax_5tuple``, next to this file);
  * their config dict has no command-line mechanism: it is built inside their ``main()``
    and handed to ``wandb.init(config=...)`` (mode "disabled") before "NUM_SEEDS" is
    read, so ``--num-seeds`` is written into that dict there; nothing else of it changes;
  * ``jax.tree_map``, which their file calls once and JAX 0.6 removed, is put back as
    ``jax.tree_util.tree_map``;
  * ``jax.block_until_ready``, which they call on the output of their vmapped train, is
    wrapped to keep that output, so the final parameters can be scored afterwards.
Then their file runs with runpy as ``__main__``. The wall time is that of their
``main()`` (compiling included), measured after the imports, as qlearn's is measured
around ``qlearn.train``. Afterwards, outside the timing, each seed's final online network
plays 10 greedy episodes of CartPole-v1 (to termination or the 500-step limit).

    python purejaxrl_dqn.py PEER_DIR/purejaxrl/dqn.py [--num-seeds 8]

Prints one JSON line.
"""

import argparse
import json
import os
import runpy
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gymnax_5tuple  # noqa: E402,F401  (patches gymnax's LogWrapper.step on import)

import flashbax  # noqa: E402,F401  (imported before the clock, as qlearn is)
import gymnax  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import wandb  # noqa: E402

if not hasattr(jax, "tree_map"):  # removed in JAX 0.6; their file calls it once
    jax.tree_map = jax.tree_util.tree_map
NUM_EVAL_EPISODES = 10


def greedy_returns(apply_fn, params, key, num_episodes=NUM_EVAL_EPISODES):
    """Undiscounted returns [episodes] of greedy play with one seed's params."""
    env, env_params = gymnax.make("CartPole-v1")
    key, reset_key = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(reset_key, num_episodes), env_params)

    def cond(carry):
        return ~jnp.all(carry[2])

    def body(carry):
        obs, state, done, returns, key = carry
        key, step_key = jax.random.split(key)
        actions = jnp.argmax(apply_fn(params, obs), axis=-1)
        obs, state, reward, terminated, truncated, _ = jax.vmap(
            env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(step_key, num_episodes), state, actions, env_params)
        returns = returns + jnp.where(done, 0.0, reward)
        return obs, state, done | terminated | truncated, returns, key

    carry = (obs, state, jnp.zeros(num_episodes, bool), jnp.zeros(num_episodes), key)
    return jax.lax.while_loop(cond, body, carry)[3]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("script")
    parser.add_argument("--num-seeds", type=int, default=None)
    args = parser.parse_args()

    seen = {}
    wandb_init = wandb.init

    def init(*a, **kw):
        if args.num_seeds is not None:
            kw["config"]["NUM_SEEDS"] = args.num_seeds
        seen["config"] = dict(kw["config"])
        return wandb_init(*a, **kw)

    block_until_ready = jax.block_until_ready

    def keep(x):
        seen["outs"] = block_until_ready(x)
        return seen["outs"]

    wandb.init, jax.block_until_ready = init, keep
    sys.argv = [args.script]
    start = time.perf_counter()
    module = runpy.run_path(args.script, run_name="__main__")
    wall = time.perf_counter() - start
    wandb.init, jax.block_until_ready = wandb_init, block_until_ready

    config = seen["config"]
    train_state = seen["outs"]["runner_state"][0]
    network = module["QNetwork"](action_dim=2)
    keys = jax.random.split(jax.random.PRNGKey(12345), config["NUM_SEEDS"])
    returns = jax.jit(jax.vmap(lambda p, k: greedy_returns(network.apply, p, k)))(
        train_state.params, keys)
    finals = [float(r) for r in jnp.mean(returns, axis=-1)]
    print(json.dumps({"library": "purejaxrl", "num_seeds": config["NUM_SEEDS"],
                      "wall_s": round(wall, 2), "final_eval_return": finals,
                      "final_eval_return_mean": sum(finals) / len(finals),
                      "timesteps": int(jnp.max(train_state.timesteps)),
                      "updates": int(jnp.max(train_state.n_updates)),
                      "config": {k: v for k, v in config.items()
                                 if k not in ("ENTITY", "PROJECT")}}), flush=True)


if __name__ == "__main__":
    main()
