"""The host loop's replay adapters: windows of [steps, num_envs] rows (some invalid) into
``qlearn.replay.uniform`` (whole observations) or ``qlearn.replay.frames`` (each Atari
frame stored once)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from qlearn.replay import prioritized, uniform

_TRANSITION_FIELDS = {f.name for f in dataclasses.fields(uniform.Transition)}


def transition(**fields) -> uniform.Transition:
    """A Transition from the fields this version of it has."""
    return uniform.Transition(**{k: v for k, v in fields.items() if k in _TRANSITION_FIELDS})


class UniformReplay:
    """``qlearn.replay.uniform`` fed a window of [steps, num_envs] rows, some invalid.

    Replayed through the agent's window sampler (n-step), which finds an env's next step
    ``num_envs`` slots on: true while every row is valid (same-step autoreset). With
    the agent's ``prioritized_replay`` the buffer is ``qlearn.replay.prioritized``'s.
    """

    def __init__(self, agent, num_envs: int):
        self.agent, self.num_envs = agent, num_envs

    def init(self, example_obs, capacity: int, num_envs: int):
        example = transition(obs=example_obs, action=self.agent.example_action(),
                              reward=jnp.float32(0),
                              discount=jnp.float32(0), next_obs=example_obs,
                              action_prob=jnp.float32(0), last=jnp.bool_(False))
        if getattr(self.agent.config, "prioritized_replay", False):
            return prioritized.init(example, capacity,
                                    (self.agent.config.n_step - 1) * self.num_envs)
        return uniform.init(example, capacity)

    def add_window(self, buffer, window, gamma):
        def add_step(buffer, row):
            transitions = transition(
                obs=row["obs"], action=row["action"], reward=row["reward"],
                discount=gamma * (1.0 - row["terminated"].astype(jnp.float32)),
                next_obs=row["next_obs"], action_prob=row["action_prob"], last=row["last"])
            if prioritized.is_prioritized(buffer):
                return prioritized.add_masked(buffer, transitions, row["valid"],
                                              add_masked), None
            return add_masked(buffer, transitions, row["valid"]), None

        return jax.lax.scan(add_step, buffer, window)[0]

    def sample(self, buffer, key, beta=None):
        if beta is None:
            return self.agent.sample(buffer, key, self.num_envs)
        return self.agent.sample(buffer, key, self.num_envs, beta)


class FrameReplay:
    """``qlearn.replay.frames`` (each frame stored once, stacks rebuilt when sampled) fed
    the same windows; for observations [stack, height, width] uint8 (Atari)."""

    def __init__(self, stack_size: int, batch_size: int, n_step: int,
                 prioritized_replay: bool = False):
        self.stack_size, self.batch_size, self.n_step = stack_size, batch_size, n_step
        self.prioritized_replay = prioritized_replay  # qlearn.replay.prioritized_frames

    def _module(self):
        from qlearn.replay import frames, prioritized_frames

        return prioritized_frames if self.prioritized_replay else frames

    def init(self, example_obs, capacity: int, num_envs: int):
        return self._module().init(example_obs.shape[1:], capacity, num_envs)

    def add_window(self, buffer, window, gamma):
        module = self._module()

        def add_step(buffer, row):
            discount = gamma * (1.0 - row["terminated"].astype(jnp.float32))
            return module.add(buffer, row["obs"][:, -1], row["first"], row["action"],
                              row["reward"], discount, row["action_prob"], row["last"],
                              row["episode_end"], row["next_obs"][:, -1], row["valid"]), None

        return jax.lax.scan(add_step, buffer, window)[0]

    def sample(self, buffer, key, beta=None):
        if self.prioritized_replay:
            batch = self._module().sample(buffer, key, self.batch_size, self.stack_size,
                                          self.n_step, beta)
        else:
            batch = self._module().sample(buffer, key, self.batch_size, self.stack_size,
                                          self.n_step)
        # Without the barrier XLA fuses the frame gather into the first convolution and
        # runs it about 2x slower.
        transitions, continues, *drawn = jax.lax.optimization_barrier(batch)
        indices, weights = drawn if drawn else (None, None)
        return uniform.Window(transition(**transitions), continues, weights=weights,
                              indices=indices)


def add_masked(buffer: uniform.ReplayBuffer, batch, valid) -> uniform.ReplayBuffer:
    """Add the rows of ``batch`` (leading dim n) where ``valid`` [n] holds, in order."""
    capacity = buffer.capacity
    count = jnp.sum(valid.astype(jnp.int32))
    offset = jnp.cumsum(valid.astype(jnp.int32)) - 1
    index = jnp.where(valid, (buffer.position + offset) % capacity, capacity)
    storage = jax.tree_util.tree_map(lambda s, x: s.at[index].set(x, mode="drop"),
                                     buffer.storage, batch)
    return uniform.ReplayBuffer(storage, ((buffer.position + count) % capacity).astype(jnp.int32),
                                jnp.minimum(buffer.size + count, capacity).astype(jnp.int32))
