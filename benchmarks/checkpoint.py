"""Checkpoint figures; prints one JSON object per result line.

* size and write time of a full checkpoint (parameters, optimiser, replay, env states,
  keys, counters, metrics) for the default CartPole-v1 run and for a 1M-transition
  Breakout-MinAtar buffer (float32 observations, as gymnax gives them);
* the overhead of checkpointing at the default period: the default CartPole run with
  its default ``checkpoint_period`` against the same run checkpointing only at the end,
  alternated, both warm (compilation cache filled by a first run);
* the host loop's frame replay (Atari): a 1M-frame replay (7 GB) is kept beside the
  checkpoint and written incrementally (``qlearn.loops.replay_files``). Printed: the
  time and size of the whole replay's file (written once per buffer's worth of new
  frames) and of one checkpoint period's delta, the host loop's time per env step on an
  Atari-shaped env (84x84 uint8 frames, stack 4, Nature CNN) on this machine, and the
  overhead fraction: (delta + whole x period / capacity) / (period x step time), against
  writing the whole replay at every checkpoint.

    python benchmarks/checkpoint.py [--frames-only] [--capacity N]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np
from gymnasium.wrappers import FrameStackObservation

import qlearn
from qlearn import api
from qlearn.experiment import checkpoint
from qlearn.experiment.run_folder import config_dict
from qlearn.loops import host, jax_native
from qlearn.loops.replay_files import ReplayFiles
from qlearn.replay import frames


def _write_figures(name: str, agent_config, train_config) -> None:
    trainer = jax_native.JaxNativeTrainer(agent_config, train_config)
    init = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))
    runner = jax.block_until_ready(init(jax_native.seed_keys(train_config),
                                        qlearn.agents.dqn.hyperparams(agent_config)))
    header = {"kind": "run", "config": config_dict("dqn", agent_config, train_config),
              "step": 0, "rows": [], "wall_s": 0.0}
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "step.ckpt"
        start = time.perf_counter()
        size = checkpoint.save(path, runner, header)
        write_s = time.perf_counter() - start
        start = time.perf_counter()
        checkpoint.load(path, trainer.state_template())
        read_s = time.perf_counter() - start
    print(json.dumps({"benchmark": "checkpoint_size", "run": name,
                      "buffer_size": agent_config.buffer_size, "size_mb": round(size / 1e6, 1),
                      "write_s": round(write_s, 3), "read_s": round(read_s, 3)}), flush=True)


def _overhead(repeats: int = 3) -> None:
    api.enable_compilation_cache(tempfile.mkdtemp(prefix="qlearn-bench-cache-"))
    default_period = qlearn.TrainConfig().checkpoint_period
    total = qlearn.TrainConfig().total_steps

    def timed(period):
        with tempfile.TemporaryDirectory() as folder:
            start = time.perf_counter()
            qlearn.train(out=Path(folder) / "run", checkpoint_period=period)
            return time.perf_counter() - start

    timed(total)  # compile once into the cache
    times = {"default": [], "end_only": []}
    for _ in range(repeats):
        times["end_only"].append(timed(total))
        times["default"].append(timed(default_period))
    with_ckpt, without = statistics.median(times["default"]), statistics.median(times["end_only"])
    print(json.dumps({"benchmark": "checkpoint_overhead", "checkpoint_period": default_period,
                      "total_steps": total, "median_wall_s_default": round(with_ckpt, 2),
                      "median_wall_s_end_only": round(without, 2),
                      "overhead_fraction": round(with_ckpt / without - 1, 3)}), flush=True)


class _AtariShaped(gym.Env):
    """84x84 uint8 random frames, 4 actions, 500-step episodes: Atari's shapes, no ROM."""

    metadata = {"render_modes": []}
    observation_space = gym.spaces.Box(0, 255, (84, 84), np.uint8)
    action_space = gym.spaces.Discrete(4)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.integers(0, 256, (84, 84), dtype=np.uint8), {}

    def step(self, action):
        self.t += 1
        frame = self.np_random.integers(0, 256, (84, 84), dtype=np.uint8)
        return frame, float(action == 0), False, self.t >= 500, {}


def _atari_shaped():
    return FrameStackObservation(_AtariShaped(), 4, padding_type="reset")


def _host_step_seconds(num_steps: int = 2_048) -> float:
    """Seconds per env step of the host loop (DQN, Nature CNN, frame replay) once
    learning runs, from a run of ``num_steps`` after a compiling one."""
    agent = qlearn.DQNConfig(network="nature_cnn", buffer_size=20_000, batch_size=32,
                             learning_starts=256, train_period=4)

    def run(total):
        train = qlearn.TrainConfig(env="AtariShaped", loop="host", num_envs=8,
                                   total_steps=total, eval_period=total,
                                   num_eval_episodes=1, num_heldout_states=8)
        trainer = host.make_trainer(agent, train, env=_atari_shaped, replay="frames")
        try:
            state = trainer.init_state(trainer.hyperparams)
            plan = trainer.chunk_plans(0)[0]
            first = (0, agent.learning_starts // trainer.sizes.iteration_steps, False)
            state, _ = trainer.run_chunk(state, trainer.hyperparams, first)  # compiles too
            rest = (state.step, plan[1] - first[1], False)
            start = time.perf_counter()
            state, _ = trainer.run_chunk(state, trainer.hyperparams, rest)
            jax.block_until_ready(state.agent.params)
            return (time.perf_counter() - start) / (rest[1] * trainer.sizes.iteration_steps)
        finally:
            trainer.close()

    run(512)
    return run(num_steps)


def _frame_replay_overhead(capacity: int, period: int, num_envs: int = 8) -> None:
    """Write a full ``capacity``-frame replay beside a checkpoint, then one period's
    delta, with ``qlearn.loops.replay_files``; print sizes, times and the overhead."""
    slots = -(-capacity // num_envs)
    shape = (num_envs, slots)
    # numpy zeros: the pages stay unallocated until written, the file is full size.
    buffer = frames.FrameBuffer(
        frames=np.zeros(shape + (84, 84), np.uint8), action=np.zeros(shape, np.int32),
        reward=np.zeros(shape, np.float32), discount=np.zeros(shape, np.float32),
        action_prob=np.zeros(shape, np.float32), last=np.zeros(shape, bool),
        first=np.zeros(shape, bool), starts=np.ones(shape, bool),
        position=np.zeros(num_envs, np.int32), size=np.full(num_envs, slots, np.int32))
    store = ReplayFiles(shape)
    writes = np.full(num_envs, slots, np.int64)
    with tempfile.TemporaryDirectory(dir=".") as folder:
        start = time.perf_counter()
        store.save(Path(folder), 0, buffer, writes, keep=3)
        full_s, full_bytes = time.perf_counter() - start, store.bytes_written
        per_env = period // num_envs
        buffer = buffer.replace(position=(buffer.position + per_env) % slots)
        start = time.perf_counter()
        store.save(Path(folder), period, buffer, writes + per_env, keep=3)
        delta_s, delta_bytes = time.perf_counter() - start, store.bytes_written - full_bytes
    step_s = _host_step_seconds()
    period_s = period * step_s
    incremental = (delta_s + full_s * period / capacity) / period_s
    print(json.dumps({"benchmark": "frame_replay_checkpoint", "capacity": capacity,
                      "checkpoint_period": period, "full_file_gb": round(full_bytes / 1e9, 2),
                      "full_write_s": round(full_s, 2),
                      "delta_file_mb": round(delta_bytes / 1e6, 1),
                      "delta_write_s": round(delta_s, 2),
                      "host_step_ms": round(step_s * 1e3, 3),
                      "training_s_per_period": round(period_s, 1),
                      "overhead_fraction_incremental": round(incremental, 4),
                      "overhead_fraction_whole_every_period": round(full_s / period_s, 4)}),
          flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames-only", action="store_true")
    parser.add_argument("--capacity", type=int, default=1_000_000)
    parser.add_argument("--period", type=int, default=qlearn.TrainConfig().checkpoint_period)
    args = parser.parse_args()
    if not args.frames_only:
        _write_figures("CartPole-v1 defaults", qlearn.DQNConfig(), qlearn.TrainConfig())
        _write_figures("Breakout-MinAtar, 1M transitions",
                       qlearn.DQNConfig(buffer_size=1_000_000),
                       qlearn.TrainConfig(env="Breakout-MinAtar", num_heldout_states=64))
        _overhead()
    _frame_replay_overhead(args.capacity, args.period)


if __name__ == "__main__":
    main()
