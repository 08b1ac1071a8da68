"""Where the time of qlearn's CleanRL-settings CartPole run goes (one JSON line per part).

Builds the run of ``benchmarks/peers.py`` (DQN, CleanRL settings, 10 envs, 500k env
steps, one evaluation at the end) and times its parts separately: building the trainer,
compiling the init and the chunk program, the init, each chunk (collection only before
learning_starts; collection + gradient steps after), the host's work between chunks, and
the evaluation. Also counts the instructions of the compiled chunk (copies, whiles,
conditionals, fusions) so a change to the loop body can be seen in the program.

    python benchmarks/profile_cleanrl.py [--seeds 1] [--hlo-out FILE]
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cartpole import CLEANRL, CLEANRL_STEPS  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--hlo-out", default=None, help="write the compiled chunk's HLO here")
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    import qlearn
    from qlearn.experiment.configs import make_configs
    from qlearn.loops.jax_native import make_trainer

    t0 = time.perf_counter()
    agent_config, train_config = make_configs(
        qlearn.DQNConfig(**CLEANRL), env="CartPole-v1", num_seeds=args.seeds,
        total_steps=CLEANRL_STEPS, num_envs=10, eval_period=CLEANRL_STEPS,
        num_eval_episodes=10)
    trainer = make_trainer(agent_config, train_config)
    hp = trainer.hyperparams
    report = {"seeds": args.seeds, "build_s": time.perf_counter() - t0}

    t = time.perf_counter()
    state = jax.block_until_ready(trainer.init_state(hp))
    report["init_compile_and_run_s"] = time.perf_counter() - t

    chunk = jax.jit(jax.vmap(trainer.chunk, in_axes=(0, None, None)), donate_argnums=0)
    plans = trainer.chunk_plans(0)
    example_plan = (jnp.int32(0), jnp.int32(1), jnp.bool_(False))
    t = time.perf_counter()
    lowered = chunk.lower(state, hp, example_plan)
    report["chunk_trace_lower_s"] = time.perf_counter() - t
    t = time.perf_counter()
    compiled = lowered.compile()
    report["chunk_compile_s"] = time.perf_counter() - t
    text = compiled.as_text()
    if args.hlo_out:
        Path(args.hlo_out).write_text(text)
    opcodes = collections.Counter(re.findall(r" ([a-z\-]+)\(", text))
    report["hlo"] = {k: opcodes[k] for k in ("copy", "while", "conditional", "fusion",
                                              "dynamic-update-slice", "gather", "scatter",
                                              "custom-call", "dot")}
    report["hlo_instructions"] = sum(opcodes.values())

    walls, hosts = [], []
    for start, iterations, evaluate in plans:
        t = time.perf_counter()
        state, metrics = compiled(state, hp, (jnp.int32(start), jnp.int32(iterations),
                                              jnp.bool_(evaluate)))
        jax.block_until_ready(state)
        walls.append((start, iterations, bool(evaluate), time.perf_counter() - t))
        t = time.perf_counter()
        metrics = jax.device_get(metrics)
        hosts.append(time.perf_counter() - t)
    learn_start = agent_config.learning_starts
    collect = [w for s, n, e, w in walls if s + n * 10 <= learn_start and not e]
    learn = [(n, w) for s, n, e, w in walls if s >= learn_start and not e]
    last = walls[-1]
    per_iter_learn = sum(w for _, w in learn) / sum(n for n, _ in learn)
    report.update(
        chunks=len(plans),
        chunk_walls_s=[round(w, 3) for *_, w in walls],
        collect_only_ms_per_iteration=1e3 * sum(collect) / max(
            1, sum(n for s, n, e, w in walls if s + n * 10 <= learn_start and not e)),
        learn_ms_per_iteration=1e3 * per_iter_learn,
        last_chunk_with_eval_s=last[3],
        eval_s_estimate=last[3] - last[1] * per_iter_learn,
        host_between_chunks_s=sum(hosts),
        final_eval_return=[float(x) for x in np.asarray(metrics["eval_return_mean"])],
        total_s=time.perf_counter() - t0)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                      for k, v in report.items()}), flush=True)


if __name__ == "__main__":
    main()
