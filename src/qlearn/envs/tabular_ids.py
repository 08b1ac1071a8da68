"""The finite MDPs' ids, in a module that imports nothing: ``qlearn tabular --help``
lists them without loading JAX. The models are built by ``qlearn.envs.gridworld``
(``GRIDWORLDS``, from ``GRIDWORLD_SPECS``) and ``qlearn.envs.toy_text`` (``gymnasium_mdp``).
"""

# qlearn's GridWorlds: id -> ``make_gridworld``'s arguments. The 10x10 has two wall
# segments, so its shortest paths bend.
GRIDWORLD_SPECS = {
    "GridWorld-5x5": dict(num_rows=5, num_cols=5),
    "GridWorld-5x5-Slippery": dict(num_rows=5, num_cols=5, slip_prob=0.2),
    "GridWorld-10x10": dict(num_rows=10, num_cols=10,
                            walls=tuple([(3, c) for c in range(0, 7)]
                                        + [(6, c) for c in range(3, 10)]),
                            max_steps_in_episode=200),
}

# Gymnasium toy-text ports: qlearn id -> (Gymnasium id, make kwargs, time limit in env
# steps).
GYMNASIUM_IDS = {
    "FrozenLake-4x4": ("FrozenLake-v1", {"is_slippery": True}, 100),
    "FrozenLake-8x8": ("FrozenLake8x8-v1", {"is_slippery": True}, 200),
    "CliffWalking": ("CliffWalking-v1", {}, 500),
    "Taxi": ("Taxi-v4", {}, 200),
}

# Gymnasium's own ids of the ports -> qlearn's id (the same model).
TABULAR_ALIASES = {gym_id: qlearn_id for qlearn_id, (gym_id, _, _) in GYMNASIUM_IDS.items()}

# A "-coords" suffix on a grid id gives (row, col) observations instead of one-hot.
COORDS = "-coords"


def tabular_ids(coords: bool = True) -> list[str]:
    """Ids of the finite MDPs (GridWorlds, Gymnasium toy-text ports by qlearn's and by
    Gymnasium's id, e.g. FrozenLake-4x4 and FrozenLake-v1); with ``coords``, also the
    "-coords" variants of qlearn's grid ids."""
    base = list(GRIDWORLD_SPECS) + list(GYMNASIUM_IDS)
    coord_ids = [i + COORDS for i in base if i != "Taxi"] if coords else []
    return base + list(TABULAR_ALIASES) + coord_ids
