"""Tier 3: CartPole-v1 ends solved with the defaults, and Acrobot-v1 and MountainCar-v0
learn with their presets, each judged on the end of the run (its final greedy
evaluation), not its best moment."""

from collections import defaultdict

import pytest

import qlearn

pytestmark = pytest.mark.learning

SOLVED = 475.0


@pytest.mark.slow
def test_the_defaults_end_solved():
    # The defaults (100k env steps; benchmarks/defaults.py chose them: 20, 19 and 19 of
    # 20 seeds end >= 475 on three seed sets), three seeds vmapped in one program; each
    # seed's FINAL greedy evaluation (20 episodes) must be >= 475.
    result = qlearn.train(env="CartPole-v1", seeds=3, out=None)
    final = defaultdict(list)
    for row in result.metrics:
        final[row["seed"]].append((row["step"], row["eval_return_mean"]))
    assert sorted(final) == [0, 1, 2]
    assert all(curve[-1][0] == result.train_config.total_steps for curve in final.values())
    assert result.train_config.num_eval_episodes >= 20
    ends = {seed: curve[-1][1] for seed, curve in final.items()}
    assert all(value >= SOLVED for value in ends.values()), ends


def _final_evaluation_with_the_env_preset(env_id: str, preset: str, steps: int) -> float:
    """One seed's final greedy evaluation with the preset ``--env env_id`` takes. One seed,
    not three: the preset's seed-to-seed spread is the benchmark's to judge (30 seeds), and
    on this CPU each vmapped seed of the preset's network adds most of a run's time."""
    agent, train = qlearn.api.make_configs(env=env_id, num_seeds=1,
                                           preset=qlearn.presets.for_env(env_id))
    assert train.preset == preset and train.num_eval_episodes >= 20
    result = qlearn.train(agent, train_config=train, out=None)
    last = max(row["step"] for row in result.metrics)
    ends = [row["eval_return_mean"] for row in result.metrics if row["step"] == last]
    assert last == steps and len(ends) == 1
    return ends[0]


@pytest.mark.slow
def test_acrobot_takes_its_preset_and_ends_learnt():
    # --env Acrobot-v1 takes the acrobot preset (100k env steps, 20 evaluation episodes;
    # benchmarks/defaults.py --env Acrobot-v1: 29 of 30 seeds end >= -80, the RL Zoo's
    # score, the lowest at -85.3). The FINAL evaluation must be >= -100 (a random policy
    # scores about -500, the episode cap): a margin below the benchmark's lowest seed.
    end = _final_evaluation_with_the_env_preset("Acrobot-v1", "acrobot", 100_000)
    assert end >= -100, end


@pytest.mark.slow
def test_mountaincar_takes_its_preset_and_ends_at_the_flag():
    # --env MountainCar-v0 takes the mountaincar preset (120k env steps, 20 evaluation
    # episodes, epsilon-z-greedy; benchmarks/defaults.py --env MountainCar-v0: 30 of 30
    # seeds end >= -110, the goal set by the RL Zoo's -100.8; a seed that never finds the
    # flag ends at -200, the episode cap). The FINAL evaluation must be >= -110.
    end = _final_evaluation_with_the_env_preset("MountainCar-v0", "mountaincar", 120_000)
    assert end >= -110, end


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["qr_dqn", "iqn"])
def test_the_quantile_algorithms_defaults_end_solved(algo):
    # `qlearn train --algo qr_dqn` / `iqn` with no other flag (benchmarks/defaults.py
    # --algo: the docs' benchmarks page has the 20-seed counts). Three seeds vmapped,
    # judged on each seed's FINAL greedy evaluation (20 episodes): at least two of three
    # end >= 475 and none below 300 (a 3-seed test cannot judge 19 of 20).
    result = qlearn.train(algo, env="CartPole-v1", seeds=3, out=None)
    assert type(result.agent_config) is qlearn.ALGORITHMS[algo].config_class
    last = result.train_config.total_steps
    ends = {row["seed"]: row["eval_return_mean"] for row in result.metrics
            if row["step"] == last}
    assert sorted(ends) == [0, 1, 2]
    assert sum(value >= SOLVED for value in ends.values()) >= 2, ends
    assert min(ends.values()) >= 300, ends
