"""Atari on this CPU: environment speed, update speed and FLOP rate, training speed, and
the frame replay's resident memory.

    python benchmarks/atari.py                     # all parts, Breakout
    python benchmarks/atari.py --part memory --slots 200000
    python benchmarks/atari.py --part envs --env-steps 2000   # both Atari backends

Prints one JSON line per measurement. Counts are agent steps (env steps; 4 frames each).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import qlearn
from qlearn.agents import dqn
from qlearn.envs import atari, gymnasium_vector
from qlearn.loops import host, host_replay
from qlearn.replay import frames, uniform

GAME = "ALE/Breakout-v5"


def emit(**fields):
    print(json.dumps(fields), flush=True)


def rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


def env_speed(backend: str, num_envs: int, steps: int) -> tuple[float, float]:
    """(env steps per wall second, per CPU second of this process, all its threads) of
    ``num_envs`` envs of ``backend`` (``TrainConfig.atari_backend``) stepped ``steps``
    times with uniformly random actions, after a reset. On a machine shared with other
    jobs the CPU rate is the steadier one: it does not count the time spent waiting for
    a core."""
    envs = gymnasium_vector.env_factory(GAME, atari_backend=backend).make_vector(num_envs)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, envs.single_action_space.n, (steps, num_envs))
    start, start_cpu = time.perf_counter(), time.process_time()
    for row in actions:
        envs.step(row)
    wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    envs.close()
    return steps * num_envs / wall, steps * num_envs / cpu


def emulator_steps_per_cpu_s(steps: int) -> float:
    """Agent steps (4 frames) per CPU second of the bare emulator, one ALE stepped with
    random actions and no screen work at all: the bound of any backend on one core."""
    atari.register()
    import gymnasium as gym

    env = gym.make(GAME, frameskip=1, repeat_action_probability=0.0)
    env.reset(seed=0)
    ale = env.unwrapped.ale
    action_set = ale.getMinimalActionSet()
    actions = np.random.default_rng(0).integers(0, len(action_set), steps * atari.FRAME_SKIP)
    start = time.process_time()
    for action in actions:
        ale.act(action_set[action])
        if ale.game_over():
            ale.reset_game()
    cpu = time.process_time() - start
    env.close()
    return steps / cpu


def part_envs(steps: int, counts=(1, 4, 8)):
    """Env-only speed of both Atari backends, Gymnasium's wrappers first, then ale-py's
    vector env, for each number of envs; the bare emulator's; then native / gymnasium
    for each number of envs."""
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    rates, cpu_rates = {}, {}
    for backend in ("gymnasium", "native"):
        for num_envs in counts:
            rate, cpu_rate = env_speed(backend, num_envs, steps)
            rates[backend, num_envs], cpu_rates[backend, num_envs] = rate, cpu_rate
            emit(part="env_only", game=GAME, backend=backend, num_envs=num_envs,
                 env_steps=steps * num_envs, env_steps_per_s=round(rate, 1),
                 frames_per_s=round(rate * atari.FRAME_SKIP, 1),
                 env_steps_per_cpu_s=round(cpu_rate, 1), loadavg=load)
    emit(part="emulator_only", game=GAME, env_steps=steps,
         env_steps_per_cpu_s=round(emulator_steps_per_cpu_s(steps), 1), loadavg=load)
    for num_envs in counts:
        emit(part="env_only_ratio", game=GAME, num_envs=num_envs,
             native_over_gymnasium=round(rates["native", num_envs]
                                         / rates["gymnasium", num_envs], 2),
             native_over_gymnasium_1_env=round(rates["native", num_envs]
                                               / rates["gymnasium", 1], 2),
             native_over_gymnasium_per_cpu_s=round(cpu_rates["native", num_envs]
                                                   / cpu_rates["gymnasium", num_envs], 2))


def part_update(batch_size: int, repeats: int):
    config = dqn.DQNConfig(network="nature_cnn", batch_size=batch_size, double_q=False,
                           loss="huber")
    agent = dqn.DQN(config, num_actions=4)
    hp = dqn.hyperparams(config)
    state = agent.init(jax.random.PRNGKey(0), jnp.zeros((4, 84, 84), jnp.uint8), hp)
    key = jax.random.PRNGKey(1)
    frames_ = lambda k: jax.random.randint(k, (batch_size, 1, 4, 84, 84), 0, 255).astype(
        jnp.uint8)
    one = (batch_size, 1)
    batch = uniform.Window(host_replay.transition(
        obs=frames_(key), action=jnp.zeros(one, jnp.int32), reward=jnp.ones(one),
        discount=jnp.full(one, 0.99), action_prob=jnp.ones(one),
        next_obs=frames_(jax.random.PRNGKey(2)), last=jnp.zeros(one, bool)),
        jnp.zeros(one, bool))
    update = jax.jit(agent.update)
    compiled = update.lower(state, hp, batch).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan")))
    state, loss = update(state, hp, batch)
    loss.block_until_ready()
    start = time.perf_counter()
    for _ in range(repeats):
        state, loss = update(state, hp, batch)
    loss.block_until_ready()
    wall = time.perf_counter() - start
    # By hand, per sample: conv1 20*20*32*(8*8*4)*2 + conv2 9*9*64*(4*4*32)*2 +
    # conv3 7*7*64*(3*3*64)*2 + fc 3136*512*2 + head 512*4*2 multiply-adds as 2 FLOPs.
    forward = 20 * 20 * 32 * 256 * 2 + 9 * 9 * 64 * 512 * 2 + 7 * 7 * 64 * 576 * 2 + \
        3136 * 512 * 2 + 512 * 4 * 2
    by_hand = batch_size * forward * (3 + 1)  # online forward + backward (~2x), target forward
    emit(part="update_only", network="nature_cnn", batch_size=batch_size,
         updates_per_s=round(repeats / wall, 2), ms_per_update=round(1e3 * wall / repeats, 2),
         flops_per_update_xla=flops, flops_per_update_by_hand=by_hand,
         gflops_per_s=round(flops / (wall / repeats) / 1e9, 1))


def part_train(total_steps: int):
    # Two chunks (a chunk ends at each checkpoint period); the second one, learning all
    # along with everything compiled, gives the steady rate.
    agent, train = qlearn.api.make_configs(env=GAME, preset="atari-light",
                                           total_steps=total_steps, eval_period=10**9,
                                           checkpoint_period=total_steps // 2,
                                           learning_starts=1_000, num_eval_episodes=1,
                                           eval_epsilon=1.0, num_heldout_states=16)
    trainer = host.make_trainer(agent, train)
    times = {}

    def on_chunk(state, metrics):
        times[int(metrics["step"][0])] = time.perf_counter()

    hp = dqn.hyperparams(agent)
    start = time.perf_counter()
    trainer.run(on_chunk, hp)
    wall = time.perf_counter() - start
    trainer.close()
    (mid, t_mid), (end, t_end) = sorted(times.items())[-2:]
    emit(part="train", game=GAME, preset="atari-light", num_envs=train.num_envs,
         train_period=agent.train_period, batch_size=agent.batch_size,
         env_steps=total_steps, wall_s=round(wall, 1),
         env_steps_per_s_incl_compile=round(total_steps / wall, 1),
         env_steps_per_s_steady=round((end - mid) / (t_end - t_mid), 1),
         updates_per_s_steady=round((end - mid) / agent.train_period / (t_end - t_mid), 1))


def _filled_buffer(slots: int):
    """A frame buffer of ``slots`` slots (4 envs) with every slot written (pages touched)."""
    buffer = frames.init((84, 84), slots, 4)
    add = jax.jit(frames.add, donate_argnums=0)
    rng = np.random.default_rng(0)
    frame = jnp.asarray(rng.integers(0, 255, (4, 84, 84), dtype=np.uint8))
    ones = jnp.ones(4, bool)
    for _ in range(slots // 4 + 1):
        buffer = add(buffer, frame, ~ones, jnp.zeros(4, jnp.int32), jnp.zeros(4),
                     jnp.ones(4), jnp.ones(4), ~ones, ~ones, frame, ones)
    return jax.block_until_ready(buffer)


def part_memory(slots: int):
    """Resident memory of two filled buffers, ``slots / 2`` then ``slots``. The first pays
    the one-off costs (JAX's runtime, the compiled add); the growth of resident memory
    for the second, divided by its slots, is the cost of a transition."""
    base = rss_bytes()
    small = _filled_buffer(slots // 2)
    after_small = rss_bytes()
    large = _filled_buffer(slots)
    after_large = rss_bytes()
    leaves = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(large))
    per_slot = (after_large - after_small) / slots
    del small
    emit(part="memory", slots=slots, buffer_bytes=leaves,
         bytes_per_transition=round(leaves / slots, 1),
         rss_increase_bytes_small=after_small - base,
         rss_increase_bytes_large=after_large - after_small,
         rss_bytes_per_transition=round(per_slot, 1),
         projected_1m_gb=round(1e6 * per_slot / 1e9, 2),
         stacked_obs_and_next_obs_1m_gb=round(1e6 * 2 * 4 * 84 * 84 / 1e9, 1))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--part", choices=("envs", "update", "train", "memory", "all"),
                        default="all", nargs="+")
    parser.add_argument("--slots", type=int, default=100_000)
    parser.add_argument("--env-steps", type=int, default=2_000,
                        help="vector steps per backend and number of envs (--part envs)")
    parser.add_argument("--train-steps", type=int, default=4_000)
    args = parser.parse_args()
    args.part = set(args.part)
    if args.part & {"memory", "all"}:
        part_memory(args.slots)
    if args.part & {"envs", "all"}:
        part_envs(args.env_steps)
    if args.part & {"update", "all"}:
        part_update(batch_size=32, repeats=30)
    if args.part & {"train", "all"}:
        part_train(args.train_steps)


if __name__ == "__main__":
    main()
