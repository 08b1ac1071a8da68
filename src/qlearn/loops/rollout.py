"""The JAX-native loop's part for on-policy agents (PQN): collect a rollout, then
minibatch epochs over it. No replay, no target network; the rest of the run (chunks,
evaluation, bookkeeping, checkpoints) is the loop's and the skeleton's.

One iteration (``num_envs x rollout_steps`` env steps): ``rollout_steps`` vector steps
with the exploration policy (``JaxNativeTrainer.env_step``, transitions with PRE-reset
next observations and termination-only discounts) -> the agent's targets of every step
(PQN: Q(lambda) from the parameters that collected the rollout) -> ``num_epochs`` passes,
each over a fresh permutation of the rollout split into ``num_minibatches`` minibatches,
one gradient step each (``skeleton.gradient_steps``). Counts are env steps.
"""

from __future__ import annotations

import jax

from qlearn.loops import skeleton


def collect(trainer, hyperparams, state, num_steps: int):
    """(state after ``num_steps`` vector steps, the rollout: reward, discount, last
    [T, N] and obs, next_obs [T, N, *obs_shape], action [T, N])."""
    def step(state, _):
        state, transition = trainer.env_step(hyperparams, state)
        return state, {"obs": transition.obs, "action": transition.action,
                       "reward": transition.reward, "discount": transition.discount,
                       "last": transition.last, "next_obs": transition.next_obs}

    return jax.lax.scan(step, state, None, length=num_steps)


def minibatches(key, data: dict, num_epochs: int, num_minibatches: int) -> dict:
    """Every epoch's minibatches of the flat ``data`` ([S, ...] leaves): a fresh
    permutation per epoch, split evenly. Returns leaves [num_epochs * num_minibatches,
    S // num_minibatches, ...], epoch-major."""
    size = jax.tree_util.tree_leaves(data)[0].shape[0]
    order = jax.vmap(lambda k: jax.random.permutation(k, size))(
        jax.random.split(key, num_epochs)).reshape(-1)
    return jax.tree_util.tree_map(
        lambda x: x[order].reshape((num_epochs * num_minibatches, -1) + x.shape[1:]), data)


def iteration(trainer, hyperparams, state):
    """One rollout and its updates (see the module docstring)."""
    c = trainer.agent_config
    state, data = collect(trainer, hyperparams, state, trainer.sizes.collect_steps)
    targets = trainer.agent.targets(state.agent.params, hyperparams, data)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    key, shuffle_key = jax.random.split(state.key)
    batches = minibatches(shuffle_key, {"obs": flat(data["obs"]), "action": flat(data["action"]),
                                        "target": flat(targets)},
                          c.num_epochs, c.num_minibatches)
    agent_state, sums = skeleton.gradient_steps(trainer.agent, state.agent, hyperparams,
                                                batches, lambda batch: batch)
    return state.replace(agent=agent_state, key=key,
                         book=skeleton.count_losses(state.book, sums,
                                                    trainer.sizes.updates_per_iteration))
