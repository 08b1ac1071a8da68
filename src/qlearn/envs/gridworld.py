"""GridWorld: the sparse-reward grid of the lecture, as an exact model and a JAX env.

Cells are (row, col) with row 0 at the top; state s = row * num_cols + col. Actions are
0 up, 1 right, 2 down, 3 left (Gymnasium CliffWalking's order). A move into a wall or
off the grid leaves the agent where it is. With ``slip_prob`` p the intended move happens
with probability 1 - p, and each of the two perpendicular moves with p / 2.

Rewards (defaults give the lecture's sparse task): ``goal_reward`` (1) on the step that
enters a goal, plus ``step_reward`` (0) on every step. Entering a goal ends the episode
(a termination); ``max_steps_in_episode`` truncates it (which bootstraps). Goal and wall
cells are absorbing, terminating, reward-0 states that no episode visits as a decision
state, so they keep the state numbering a plain grid index.

Layouts can also be written as text, one string per row: "S" start, "G" goal, "#" wall,
"." free; e.g. ``make_gridworld_from_layout(["S..", ".#.", "..G"])``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from qlearn.envs.tabular_ids import GRIDWORLD_SPECS
from qlearn.envs.toy_text import MDP, TabularEnv

ACTION_NAMES = ("up", "right", "down", "left")
ACTION_DELTAS = np.array([(-1, 0), (0, 1), (1, 0), (0, -1)])
UP, RIGHT, DOWN, LEFT = range(4)


def make_gridworld(num_rows: int = 5, num_cols: int = 5, start=(0, 0), goals=None,
                   walls: Sequence[tuple[int, int]] = (), slip_prob: float = 0.0,
                   goal_reward: float | Sequence[float] = 1.0, step_reward: float = 0.0,
                   max_steps_in_episode: int = 100, name: str | None = None) -> MDP:
    """Build a GridWorld's exact model.

    Args:
      num_rows: rows of the grid (>= 1).
      num_cols: columns of the grid (>= 1).
      start: a start cell (row, col), or a sequence of cells drawn uniformly.
      goals: goal cells (default: the bottom-right cell).
      walls: blocked cells.
      slip_prob: probability in [0, 1) that the move goes perpendicular instead.
      goal_reward: reward for entering a goal; one value, or one per goal.
      step_reward: reward added on every step (e.g. -1 for a step cost).
      max_steps_in_episode: time limit in env steps.
      name: label (default "GridWorld-{rows}x{cols}").
    Returns:
      the MDP, with ``grid_shape``, ``cells`` and arrow directions set.
    Raises:
      ValueError: overlapping or out-of-grid cells, or a bad slip probability.
    """
    if num_rows < 1 or num_cols < 1:
        raise ValueError("a GridWorld needs at least one row and one column")
    if not 0.0 <= slip_prob < 1.0:
        raise ValueError(f"slip_prob={slip_prob!r}: must be in [0, 1)")
    goals = [(num_rows - 1, num_cols - 1)] if goals is None else [tuple(g) for g in goals]
    starts = [tuple(start)] if np.ndim(start) == 1 else [tuple(s) for s in start]
    walls = [tuple(w) for w in walls]
    rewards = np.broadcast_to(np.asarray(goal_reward, float), (len(goals),))
    for cell in goals + starts + walls:
        if not (0 <= cell[0] < num_rows and 0 <= cell[1] < num_cols):
            raise ValueError(f"cell {cell} is outside the {num_rows}x{num_cols} grid")
    if set(walls) & (set(goals) | set(starts)) or set(goals) & set(starts):
        raise ValueError("start, goal and wall cells must not overlap")
    if not goals:
        raise ValueError("a GridWorld needs at least one goal")

    num_states = num_rows * num_cols
    index = lambda cell: cell[0] * num_cols + cell[1]  # noqa: E731
    goal_reward_of = {index(g): float(r) for g, r in zip(goals, rewards)}
    blocked = {index(w) for w in walls}

    def move(s, a):
        row, col = divmod(s, num_cols)
        r2, c2 = row + ACTION_DELTAS[a][0], col + ACTION_DELTAS[a][1]
        if not (0 <= r2 < num_rows and 0 <= c2 < num_cols) or index((r2, c2)) in blocked:
            return s
        return index((r2, c2))

    k = 1 if slip_prob == 0.0 else 3
    shape = (num_states, 4, k)
    next_state = np.zeros(shape, np.int32)
    prob = np.zeros(shape)
    reward = np.zeros(shape)
    terminated = np.zeros(shape, bool)
    for s in range(num_states):
        absorbing = s in goal_reward_of or s in blocked
        for a in range(4):
            if absorbing:
                next_state[s, a, :], prob[s, a, 0], terminated[s, a, :] = s, 1.0, True
                continue
            moves = [a] if k == 1 else [a, (a + 1) % 4, (a + 3) % 4]
            probs = [1.0] if k == 1 else [1.0 - slip_prob, slip_prob / 2, slip_prob / 2]
            for i, (b, p) in enumerate(zip(moves, probs)):
                s2 = move(s, b)
                next_state[s, a, i], prob[s, a, i] = s2, p
                reward[s, a, i] = step_reward + goal_reward_of.get(s2, 0.0)
                terminated[s, a, i] = s2 in goal_reward_of
    start_prob = np.zeros(num_states)
    for cell in starts:
        start_prob[index(cell)] += 1.0 / len(starts)
    grid = [["."] * num_cols for _ in range(num_rows)]
    for cell in walls:
        grid[cell[0]][cell[1]] = "#"
    for cell in starts:
        grid[cell[0]][cell[1]] = "S"
    for cell in goals:
        grid[cell[0]][cell[1]] = "G"
    return MDP(next_state=next_state, prob=prob, reward=reward, terminated=terminated,
               start_prob=start_prob, max_steps_in_episode=int(max_steps_in_episode),
               name=name or f"GridWorld-{num_rows}x{num_cols}",
               grid_shape=(num_rows, num_cols), cells=tuple("".join(r) for r in grid),
               action_names=ACTION_NAMES, action_deltas=ACTION_DELTAS.copy())


def make_gridworld_from_layout(layout: Sequence[str], **kwargs) -> MDP:
    """GridWorld from text rows ("S" start, "G" goal, "#" wall, "." free); ``kwargs`` as
    in ``make_gridworld`` (slip_prob, rewards, time limit, name). Several "S" cells make
    a uniform start distribution."""
    rows = [row for row in layout]
    if len({len(r) for r in rows}) != 1:
        raise ValueError("every layout row must have the same length")
    cells = {ch: [(i, j) for i, r in enumerate(rows) for j, c in enumerate(r) if c == ch]
             for ch in "SG#"}
    unknown = {c for r in rows for c in r} - set("SG#.")
    if unknown:
        raise ValueError(f"unknown layout characters {sorted(unknown)}; use S, G, # and .")
    if not cells["S"]:
        raise ValueError("the layout needs a start cell 'S'")
    return make_gridworld(len(rows), len(rows[0]), start=cells["S"], goals=cells["G"],
                          walls=cells["#"], **kwargs)


def always_action(mdp: MDP, action: int) -> np.ndarray:
    """The deterministic policy that takes ``action`` everywhere: [S] int (e.g. RIGHT)."""
    return np.full(mdp.num_states, action, np.int64)


# The registered GridWorlds: id -> a function building its model (the ids and arguments
# are in ``qlearn.envs.tabular_ids``, listed without loading JAX).
GRIDWORLDS = {name: functools.partial(make_gridworld, name=name, **spec)
              for name, spec in GRIDWORLD_SPECS.items()}


def make_env(mdp: MDP, observation: str = "onehot") -> tuple[TabularEnv, object]:
    """(env, env_params) of a GridWorld (or any MDP) for gymnax-style use."""
    env = TabularEnv(mdp, observation)
    return env, env.default_params
