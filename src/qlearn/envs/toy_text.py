"""Finite MDPs as exact models and as JAX-native (gymnax) environments.

A finite MDP is stored the way Gymnasium's toy-text environments publish theirs
(``env.unwrapped.P[s][a] = [(prob, next_state, reward, terminated), ...]``): for every
state-action pair a short list of ``K`` outcomes, padded with probability-0 entries. That
one representation serves

* planning (``MDP.transition`` P[s, a, s'], ``MDP.continuation`` P[s, a, s'] * (1 - done),
  ``MDP.expected_reward`` R[s, a]; see ``qlearn.tabular.planning``), and
* sampling (``TabularEnv``: draw outcome k with probability prob[s, a, k]).

Termination is a property of the TRANSITION (as in Gymnasium, where e.g. Taxi's drop-off
ends the episode in a state that is also entered without ending it), so the Bellman
equation reads Q(s, a) = sum_k p_k (r_k + gamma * (1 - done_k) V(s'_k)), and no terminal
mask is needed.

Gymnasium toy-text ports (Gymnasium 1.x ids; the published model is read from
``env.unwrapped.P``):

==================  =====================  =======================================
qlearn id           Gymnasium id           time limit (env steps)
==================  =====================  =======================================
FrozenLake-4x4      FrozenLake-v1          100 (Gymnasium's), slippery
FrozenLake-8x8      FrozenLake8x8-v1       200 (Gymnasium's), slippery
CliffWalking        CliffWalking-v1        500 (Gymnasium sets none; gymnax needs one)
Taxi                Taxi-v4                200 (Gymnasium's)
==================  =====================  =======================================

A ``-coords`` suffix on a grid id gives (row, col) observations scaled to [0, 1] instead
of the default one-hot state.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from qlearn.envs import gymnax_modules
from qlearn.envs.tabular_ids import GYMNASIUM_IDS

environment = gymnax_modules.environment()
spaces = gymnax_modules.spaces()

OBSERVATIONS = ("onehot", "coords")


@dataclass(frozen=True, eq=False)
class MDP:
    """A finite MDP as per-(s, a) outcome lists, plus what is needed to draw it.

    Attributes:
      next_state: [S, A, K] int32 successor of outcome k.
      prob: [S, A, K] float64 probability of outcome k (sums to 1 over k).
      reward: [S, A, K] float64 reward of outcome k.
      terminated: [S, A, K] bool, outcome k ends the episode (a true termination).
      start_prob: [S] float64 distribution of the first state.
      max_steps_in_episode: time limit in env steps (a truncation, which bootstraps).
      name: a label for figures and messages.
      grid_shape: (num_rows, num_cols) when state s is the cell (s // num_cols,
        s % num_cols), else None.
      cells: for grids, [num_rows] strings of cell kinds: "S" start, "G" goal, "H" hole,
        "C" cliff, "#" wall, "." free; else None. Only figures read it.
      action_names: one short name per action ("up", "right", ...).
      action_deltas: [A, 2] (d_row, d_col) of each action's intended move, for arrows;
        None where actions are not moves (Taxi's pick-up/drop-off are (0, 0)).
    """

    next_state: np.ndarray
    prob: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    start_prob: np.ndarray
    max_steps_in_episode: int
    name: str = "mdp"
    grid_shape: tuple[int, int] | None = None
    cells: tuple[str, ...] | None = None
    action_names: tuple[str, ...] = ()
    action_deltas: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        s, a, k = self.next_state.shape
        for name in ("prob", "reward", "terminated"):
            if getattr(self, name).shape != (s, a, k):
                raise ValueError(f"MDP.{name} has shape {getattr(self, name).shape}, "
                                 f"expected {(s, a, k)}")
        if self.start_prob.shape != (s,):
            raise ValueError(f"MDP.start_prob has shape {self.start_prob.shape}, expected {(s,)}")
        if not np.allclose(self.prob.sum(-1), 1.0, atol=1e-9) or (self.prob < 0).any():
            raise ValueError("MDP.prob must be a distribution over outcomes for every (s, a)")
        if not np.isclose(self.start_prob.sum(), 1.0, atol=1e-9) or (self.start_prob < 0).any():
            raise ValueError("MDP.start_prob must be a distribution over states")
        if (self.next_state < 0).any() or (self.next_state >= s).any():
            raise ValueError("MDP.next_state holds a state outside [0, num_states)")

    @property
    def num_states(self) -> int:
        return self.next_state.shape[0]

    @property
    def num_actions(self) -> int:
        return self.next_state.shape[1]

    @property
    def num_outcomes(self) -> int:
        """K, the padded length of each outcome list."""
        return self.next_state.shape[2]

    @functools.cached_property
    def transition(self) -> np.ndarray:
        """P[s, a, s'] = sum_k prob_k [next_state_k = s'] (terminating outcomes included)."""
        return self._scatter(self.prob)

    @functools.cached_property
    def continuation(self) -> np.ndarray:
        """P[s, a, s'] restricted to non-terminating outcomes: the matrix that multiplies
        gamma * V(s') in the Bellman equation. Rows sum to 1 - P(episode ends)."""
        return self._scatter(self.prob * (~self.terminated))

    @functools.cached_property
    def expected_reward(self) -> np.ndarray:
        """R[s, a] = sum_k prob_k reward_k, shape [S, A]."""
        return (self.prob * self.reward).sum(-1)

    def _scatter(self, weights: np.ndarray) -> np.ndarray:
        s, a, _ = self.next_state.shape
        out = np.zeros((s, a, s))
        rows = np.arange(s)[:, None, None]
        cols = np.arange(a)[None, :, None]
        np.add.at(out, (np.broadcast_to(rows, self.next_state.shape),
                        np.broadcast_to(cols, self.next_state.shape), self.next_state), weights)
        return out

    @functools.cached_property
    def reachable(self) -> np.ndarray:
        """[S] bool: states in which the agent can have to act, i.e. reachable from a start
        state through non-terminating outcomes of any actions."""
        seen = self.start_prob > 0
        step = (self.continuation > 0).any(axis=1)  # [S, S'] some action may lead s -> s'
        frontier = seen.copy()
        while frontier.any():
            new = step[frontier].any(axis=0) & ~seen
            seen |= new
            frontier = new
        return seen

    @property
    def is_deterministic(self) -> bool:
        return bool((self.prob.max(-1) == 1.0).all())

    def with_time_limit(self, max_steps_in_episode: int) -> "MDP":
        return replace(self, max_steps_in_episode=int(max_steps_in_episode))


def mdp_from_outcomes(outcomes, num_states: int, num_actions: int, start_prob, **kwargs) -> MDP:
    """Build an MDP from Gymnasium's nested form ``outcomes[s][a] = [(p, s', r, done), ...]``.

    Outcomes with probability 0 are dropped; lists are padded to the longest one with
    probability-0 self-loops.
    """
    lists = [[[o for o in outcomes[s][a] if o[0] > 0] for a in range(num_actions)]
             for s in range(num_states)]
    k = max(len(lst) for row in lists for lst in row)
    shape = (num_states, num_actions, k)
    next_state = np.zeros(shape, np.int32)
    prob = np.zeros(shape)
    reward = np.zeros(shape)
    terminated = np.zeros(shape, bool)
    for s in range(num_states):
        for a in range(num_actions):
            next_state[s, a, :] = s
            for i, (p, s2, r, done) in enumerate(lists[s][a]):
                next_state[s, a, i], prob[s, a, i] = int(s2), float(p)
                reward[s, a, i], terminated[s, a, i] = float(r), bool(done)
    # Gymnasium stores probabilities such as 0.33333333333333337; renormalise rounding.
    prob /= prob.sum(-1, keepdims=True)
    return MDP(next_state=next_state, prob=prob, reward=reward, terminated=terminated,
               start_prob=np.asarray(start_prob, float), **kwargs)


# ----------------------------------------------------------------------------------------
# The JAX-native environment.


@struct.dataclass
class TabularEnvState(environment.EnvState):
    """time: env steps in the current episode; index: the current state s."""

    time: jax.Array
    index: jax.Array


@struct.dataclass
class TabularEnvParams(environment.EnvParams):
    """The model as device arrays (float32), so one compiled program serves any MDP of
    the same shape.

    Attributes:
      next_state: [S, A, K] int32.
      prob: [S, A, K] float32.
      cdf: [S, A, K] float32 cumulative prob over k (last entry forced to 1).
      reward: [S, A, K] float32.
      terminated: [S, A, K] bool.
      start_cdf: [S] float32 cumulative start distribution (last entry 1).
      start_prob: [S] float32.
      max_steps_in_episode: time limit in env steps (static Python int).
    """

    next_state: jax.Array = None
    prob: jax.Array = None
    cdf: jax.Array = None
    reward: jax.Array = None
    terminated: jax.Array = None
    start_cdf: jax.Array = None
    start_prob: jax.Array = None
    max_steps_in_episode: int = struct.field(pytree_node=False, default=100)


def _cdf(prob: np.ndarray) -> np.ndarray:
    cdf = np.cumsum(prob, axis=-1)
    cdf[..., -1] = 1.0  # no float rounding can let u in [0, 1) fall past the last entry
    return cdf


def sample_index(cdf, u):
    """Inverse-CDF draw: the index i with cdf[i-1] <= u < cdf[i] (u uniform in [0, 1)).

    Args:
      cdf: [n] non-decreasing, last entry 1.
      u: scalar uniform.
    Returns:
      int32 index in [0, n); entries of probability 0 are never drawn.
    """
    return jnp.sum(cdf[:-1] <= u).astype(jnp.int32)


class TabularEnv(environment.Environment):
    """A gymnax environment that draws transitions from an ``MDP``.

    Observations are one-hot over states (``observation="onehot"``, shape [S]) or the
    grid coordinates (row, col) / (num_rows - 1, num_cols - 1) (``"coords"``, shape [2]),
    float32. The current state index is ``state.index``; ``step``'s info carries the
    pre-reset index as ``info["final_state_index"]`` (beside gymnax's
    ``info["final_observation"]``) for tabular learners.
    """

    def __init__(self, mdp: MDP, observation: str = "onehot"):
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation: {observation!r} is not one of {OBSERVATIONS}")
        if observation == "coords" and mdp.grid_shape is None:
            raise ValueError(f"{mdp.name} is not a grid; it has no coordinate observation")
        self.mdp = mdp
        self.observation = observation
        self._deterministic = mdp.num_outcomes == 1
        self._fixed_start = int(np.argmax(mdp.start_prob)) if mdp.start_prob.max() == 1.0 else None
        if mdp.grid_shape is not None:
            rows, cols = mdp.grid_shape
            r, c = np.divmod(np.arange(mdp.num_states), cols)
            self._coords = np.stack([r / max(rows - 1, 1), c / max(cols - 1, 1)], -1).astype(
                np.float32)

    @property
    def default_params(self) -> TabularEnvParams:
        m = self.mdp
        return TabularEnvParams(
            next_state=jnp.asarray(m.next_state, jnp.int32),
            prob=jnp.asarray(m.prob, jnp.float32),
            cdf=jnp.asarray(_cdf(m.prob), jnp.float32),
            reward=jnp.asarray(m.reward, jnp.float32),
            terminated=jnp.asarray(m.terminated),
            start_cdf=jnp.asarray(_cdf(m.start_prob), jnp.float32),
            start_prob=jnp.asarray(m.start_prob, jnp.float32),
            max_steps_in_episode=int(m.max_steps_in_episode))

    def obs_of(self, index):
        """Observation of state ``index``: [S] one-hot or [2] coordinates, float32."""
        if self.observation == "coords":
            return jnp.asarray(self._coords)[index]
        return jax.nn.one_hot(index, self.mdp.num_states, dtype=jnp.float32)

    def outcome(self, key, index, action, params: TabularEnvParams):
        """Draw one outcome of (s, a). Returns (next index, reward, terminated)."""
        if self._deterministic:
            k = 0
        else:
            k = sample_index(params.cdf[index, action], jax.random.uniform(key))
        return (params.next_state[index, action, k], params.reward[index, action, k],
                params.terminated[index, action, k])

    def start_index(self, key, params: TabularEnvParams):
        if self._fixed_start is not None:
            return jnp.int32(self._fixed_start)
        return sample_index(params.start_cdf, jax.random.uniform(key))

    def transition(self, state, action, u_outcome, u_reset, params: TabularEnvParams):
        """``step`` without observations, its randomness given as two uniforms in [0, 1).

        The same dynamics as gymnax's ``step`` (time + 1, truncation when time reaches
        the limit, auto-reset on termination or truncation); tabular learners use it to
        draw their random numbers in bulk rather than splitting a key per step.

        Returns:
          (next TabularEnvState (reset when done), reward, terminated, truncated,
          pre-reset next state index).
        """
        if self._deterministic:
            k = 0
        else:
            k = sample_index(params.cdf[state.index, action], u_outcome)
        next_index = params.next_state[state.index, action, k]
        reward = params.reward[state.index, action, k]
        terminated = params.terminated[state.index, action, k]
        time = state.time + 1
        truncated = time >= params.max_steps_in_episode
        done = jnp.logical_or(terminated, truncated)
        if self._fixed_start is not None:
            start = jnp.int32(self._fixed_start)
        else:
            start = sample_index(params.start_cdf, u_reset)
        new_state = TabularEnvState(time=jnp.where(done, 0, time).astype(jnp.int32),
                                    index=jnp.where(done, start, next_index))
        return new_state, reward, terminated, truncated, next_index

    def step_env(self, key, state, action, params):
        next_index, reward, terminated = self.outcome(key, state.index, action, params)
        state = TabularEnvState(time=state.time + 1, index=next_index)
        return (self.obs_of(next_index), state, reward, terminated,
                {"final_state_index": next_index})

    def reset_env(self, key, params):
        index = self.start_index(key, params)
        return self.obs_of(index), TabularEnvState(time=jnp.int32(0), index=index)

    def get_obs(self, state, params=None, key=None):
        return self.obs_of(state.index)

    def is_terminated(self, state, params):
        # Termination belongs to the transition, not the state; step_env reports it.
        return jnp.zeros((), bool)

    @property
    def name(self) -> str:
        return self.mdp.name

    @property
    def num_actions(self) -> int:
        return self.mdp.num_actions

    def action_space(self, params=None):
        return spaces.Discrete(self.mdp.num_actions)

    def observation_space(self, params=None):
        shape = (2,) if self.observation == "coords" else (self.mdp.num_states,)
        return spaces.Box(0.0, 1.0, shape, jnp.float32)


# ----------------------------------------------------------------------------------------
# Gymnasium toy-text models (their ids: ``qlearn.envs.tabular_ids.GYMNASIUM_IDS``).

# Gymnasium's action orders.
_FROZEN_LAKE_ACTIONS = (("left", "down", "right", "up"), ((0, -1), (1, 0), (0, 1), (-1, 0)))
_CLIFF_ACTIONS = (("up", "right", "down", "left"), ((-1, 0), (0, 1), (1, 0), (0, -1)))
_TAXI_ACTIONS = (("south", "north", "east", "west", "pickup", "dropoff"),
                 ((1, 0), (-1, 0), (0, 1), (0, -1), (0, 0), (0, 0)))


@functools.lru_cache(maxsize=None)
def gymnasium_mdp(env_id: str) -> MDP:
    """The published model of a Gymnasium toy-text env, by qlearn id (see module docstring).

    Raises:
      KeyError: ``env_id`` is not one of ``GYMNASIUM_IDS``.
    """
    import gymnasium as gym

    gym_id, kwargs, limit = GYMNASIUM_IDS[env_id]
    env = gym.make(gym_id, **kwargs)
    u = env.unwrapped
    num_states, num_actions = u.observation_space.n, u.action_space.n
    extra: dict = {}
    if env_id.startswith("FrozenLake"):
        desc = tuple(row.tobytes().decode() for row in u.desc)
        cells = tuple(row.replace("F", ".") for row in desc)
        names, deltas = _FROZEN_LAKE_ACTIONS
        extra = dict(grid_shape=(u.nrow, u.ncol), cells=cells)
    elif env_id == "CliffWalking":
        rows, cols = u.shape
        grid = [["."] * cols for _ in range(rows)]
        grid[rows - 1] = ["S"] + ["C"] * (cols - 2) + ["G"]
        names, deltas = _CLIFF_ACTIONS
        extra = dict(grid_shape=(rows, cols), cells=tuple("".join(r) for r in grid))
    else:
        names, deltas = _TAXI_ACTIONS
    mdp = mdp_from_outcomes(u.P, num_states, num_actions, u.initial_state_distrib,
                            max_steps_in_episode=limit, name=env_id, action_names=names,
                            action_deltas=np.array(deltas), **extra)
    env.close()
    return mdp
