"""The short fixed-seed runs whose metrics must not change when the agents' code is
reorganised (``tests/test_same_bits.py``): DQN's defaults, C51 and Rainbow's parts on
CartPole, on the JAX-native loop and the host loop. ``python tests/bits_cases.py``
rewrites ``tests/data/same_bits.json`` from the current code (only ever from a commit
whose behaviour is the reference).

XLA's CPU kernels round differently from one CPU model to the next, so a run's last bits
hold on one host only. The runs are kept short enough that those differences stay at
float32 rounding (about 1e-7 relative): past some 1,500 env steps they flip a greedy
action or a prioritised sample, and the runs part. Every case stops at 1,024 env steps,
after 512 of learning."""

from __future__ import annotations

import json
import math
from pathlib import Path

FIXTURE = Path(__file__).parent / "data" / "same_bits.json"
COLUMNS = ("step", "eval_return_mean", "avg_max_q", "loss", "epsilon")
RAINBOW = dict(n_step=3, dueling=True, prioritized_replay=True, distributional=True,
               num_atoms=11, v_min=0.0, v_max=100.0, noisy_nets=True, epsilon_start=0.0,
               epsilon_end=0.0, epsilon_schedule="constant")
CASES = {
    "defaults": dict(agent={}, train={}),
    "c51": dict(agent=dict(distributional=True, num_atoms=11, v_min=0.0, v_max=100.0),
                train={}),
    "rainbow": dict(agent=RAINBOW, train={}),
    "rainbow_host": dict(agent=RAINBOW, train=dict(loop="host", num_envs=4)),
}
RELATIVE = 1e-5  # a hundred times the rounding differences seen between CPU models
SHARED_TRAIN = dict(total_steps=1_024, eval_period=512, num_eval_episodes=2,
                    num_heldout_states=64, learning_starts=512)


def run_case(name: str) -> list[dict]:
    """The case's metrics rows (two seeds on the JAX-native loop, one on the host loop),
    only the columns every version writes, floats as repr strings."""
    import qlearn

    case = CASES[name]
    train = {**SHARED_TRAIN, **case["train"]}
    agent = {"learning_starts": train.pop("learning_starts"), **case["agent"]}
    seeds = 1 if train.get("loop") == "host" else 2
    result = qlearn.train(qlearn.DQNConfig(**agent), env="CartPole-v1", seeds=seeds, out=None,
                          **train)
    rows = []
    for row in result.metrics:
        rows.append({c: (repr(float(row[c])) if isinstance(row[c], float) or
                         not float(row[c]).is_integer() else int(row[c]))
                     for c in COLUMNS if c in row and not (isinstance(row[c], float)
                                                          and math.isnan(row[c]))})
    return rows


def differences(got: list[dict], want: list[dict], rel: float = RELATIVE) -> list[str]:
    """What differs between two cases' rows: a column missing, a count unequal, or a
    float further apart than ``rel`` of the recorded value."""
    if len(got) != len(want):
        return [f"{len(got)} rows, recorded {len(want)}"]
    found = []
    for index, (a, b) in enumerate(zip(got, want)):
        if a.keys() != b.keys():
            found.append(f"row {index}: columns {sorted(a)}, recorded {sorted(b)}")
            continue
        for column in COLUMNS:
            if column not in a:
                continue
            x, y = float(a[column]), float(b[column])
            if isinstance(b[column], int) and x != y or abs(x - y) > rel * abs(y):
                found.append(f"row {index} {column}: {a[column]}, recorded {b[column]}")
    return found


if __name__ == "__main__":
    FIXTURE.parent.mkdir(exist_ok=True)
    FIXTURE.write_text(json.dumps({name: run_case(name) for name in CASES}, indent=1) + "\n")
    print(f"wrote {FIXTURE}")
