"""Tier 3: CartPole-v1 ends solved with the defaults, judged on the end of the run (its
final greedy evaluation), not its best moment."""

from collections import defaultdict

import pytest

import qlearn

pytestmark = pytest.mark.learning

SOLVED = 475.0


@pytest.mark.slow
def test_the_defaults_end_solved():
    # The defaults (100k env steps; benchmarks/defaults.py chose them: 19 of 20 seeds end
    # >= 475), three seeds vmapped in one program; each seed's FINAL greedy evaluation
    # (20 episodes) must be >= 475.
    result = qlearn.train(env="CartPole-v1", seeds=3, out=None)
    final = defaultdict(list)
    for row in result.metrics:
        final[row["seed"]].append((row["step"], row["eval_return_mean"]))
    assert sorted(final) == [0, 1, 2]
    assert all(curve[-1][0] == result.train_config.total_steps for curve in final.values())
    assert result.train_config.num_eval_episodes >= 20
    ends = {seed: curve[-1][1] for seed, curve in final.items()}
    assert all(value >= SOLVED for value in ends.values()), ends
