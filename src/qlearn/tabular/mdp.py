"""Finite-MDP helpers shared by planning, TD learning and the figures.

The model itself is ``qlearn.envs.toy_text.MDP`` (it lives in envs/ because the
JAX-native environment is drawn from it); this module re-exports it and adds policies as
arrays:

* a deterministic policy is [S] int (one action per state);
* a stochastic policy is [S, A] probabilities.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from qlearn.core import exploration
from qlearn.envs.toy_text import MDP, mdp_from_outcomes

__all__ = ["MDP", "mdp_from_outcomes", "as_probs", "behaviour_probs", "random_mdp",
           "greedy_actions"]


def as_probs(mdp: MDP, policy) -> np.ndarray:
    """A policy as [S, A] float64 probabilities (a [S] int policy becomes one-hot).

    Raises:
      ValueError: wrong shape, actions out of range, or rows that are not distributions.
    """
    policy = np.asarray(policy)
    s, a = mdp.num_states, mdp.num_actions
    if policy.shape == (s,):
        if not np.issubdtype(policy.dtype, np.integer) or policy.min() < 0 or policy.max() >= a:
            raise ValueError(f"a deterministic policy needs integer actions in [0, {a})")
        return np.eye(a)[policy]
    if policy.shape != (s, a):
        raise ValueError(f"policy has shape {policy.shape}; expected ({s},) or ({s}, {a})")
    probs = policy.astype(np.float64)
    if (probs < 0).any() or not np.allclose(probs.sum(-1), 1.0, atol=1e-6):
        raise ValueError("every row of a stochastic policy must be a distribution")
    return probs / probs.sum(-1, keepdims=True)


def greedy_actions(q) -> np.ndarray:
    """argmax_a q[s, a] per state, lowest index on ties (as ``core.exploration``). [S] int."""
    return np.argmax(np.asarray(q), axis=-1)


def behaviour_probs(kind: str, q, parameter) -> np.ndarray:
    """The exploration policy of a Q table, from ``core.exploration.policy_probs`` (the same
    function the learners act with), as [S, A] float64.

    Args:
      kind: "epsilon_greedy", "epsilon_greedy_mixture" or "boltzmann".
      q: [S, A] values.
      parameter: epsilon or temperature.
    """
    probs = jax.vmap(exploration.policy_probs, in_axes=(None, 0, None))(
        kind, jnp.asarray(q, jnp.float32), jnp.float32(parameter))
    probs = np.asarray(probs, np.float64)
    return probs / probs.sum(-1, keepdims=True)


def random_mdp(rng: np.random.Generator, num_states: int = 6, num_actions: int = 3,
               num_outcomes: int = 2, terminate_prob: float = 0.1,
               max_steps_in_episode: int = 50) -> MDP:
    """A random MDP for property tests: random successors, Dirichlet probabilities,
    rewards ~ N(0, 1), each outcome terminating with probability ``terminate_prob``."""
    shape = (num_states, num_actions, num_outcomes)
    prob = rng.dirichlet(np.ones(num_outcomes), size=shape[:2])
    return MDP(next_state=rng.integers(0, num_states, shape).astype(np.int32), prob=prob,
               reward=rng.normal(size=shape), terminated=rng.random(shape) < terminate_prob,
               start_prob=np.full(num_states, 1.0 / num_states),
               max_steps_in_episode=max_steps_in_episode, name="random",
               action_names=tuple(f"a{i}" for i in range(num_actions)))
