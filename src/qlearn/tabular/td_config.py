"""The configs of the tabular commands, each validating itself: TD control
(``qlearn.tabular.td``), planning and the GridWorld sequence
(``qlearn.experiment.tabular_run``). Counts are in environment steps (or episodes, where
a run counts episodes). Imports no JAX, so ``qlearn tabular --help`` is quick."""

from __future__ import annotations

from dataclasses import dataclass

from qlearn.core.choices import MEMORYLESS_EXPLORATIONS, SCHEDULES
from qlearn.errors import (ConfigError, check_choices, check_ints, check_unit_interval, is_int,
                           is_number, require)

ALGOS = ("q_learning", "sarsa", "expected_sarsa")
STEP_SIZES = ("constant", "inverse_count")
# dynamic programming on the exact model (``qlearn.tabular.planning``), and how policy
# iteration evaluates a policy
PLANNING_ALGOS = ("policy_iteration", "value_iteration")
ALL_ALGOS = ALGOS + PLANNING_ALGOS  # what ``qlearn tabular --algo`` takes
EVALUATIONS = ("exact", "iterative")


@dataclass(frozen=True)
class TDConfig:
    """Every tabular TD option, each stated once. Counts are in environment steps.

    Attributes:
      algo: "q_learning", "sarsa" or "expected_sarsa".
      gamma: discount in [0, 1] (1 is allowed on episodic tasks).
      step_size: "constant" (alpha = learning_rate) or "inverse_count"
        (alpha = 1 / N(s, a)^step_size_exponent).
      learning_rate: the constant step size alpha, in (0, 1].
      step_size_exponent: omega in (0.5, 1] for "inverse_count" (1: sample average;
        < 1 decays more slowly, Even-Dar & Mansour 2003).
      exploration: "epsilon_greedy" (greedy w.p. 1 - eps, each other action
        eps / (|A| - 1)), "epsilon_greedy_mixture" (uniform over all w.p. eps) or
        "boltzmann" (softmax of Q / temperature).
      epsilon_start: epsilon at env step 0, in [0, 1].
      epsilon_end: epsilon after epsilon_decay_steps env steps, in [0, 1].
      temperature_start: Boltzmann temperature at env step 0 (> 0).
      temperature_end: Boltzmann temperature after epsilon_decay_steps env steps (> 0).
      epsilon_schedule: "constant" (the start value), "linear" or "exponential",
        applied to epsilon, or to the temperature with "boltzmann" (DQNConfig's name).
      epsilon_decay_steps: env steps over which the schedule moves (>= 1).
      initial_q: the value every table entry starts at (optimism explores).
    """

    algo: str = "q_learning"
    gamma: float = 0.99
    step_size: str = "constant"
    learning_rate: float = 0.1
    step_size_exponent: float = 1.0
    exploration: str = "epsilon_greedy"
    epsilon_start: float = 0.1
    epsilon_end: float = 0.1
    temperature_start: float = 1.0
    temperature_end: float = 1.0
    epsilon_schedule: str = "constant"
    epsilon_decay_steps: int = 10_000
    initial_q: float = 0.0

    def validate(self) -> None:
        """Check every field before anything is compiled; one-line ConfigError."""
        check_choices(self, {"algo": ALGOS, "step_size": STEP_SIZES,
                             "exploration": MEMORYLESS_EXPLORATIONS,
                             "epsilon_schedule": SCHEDULES})
        check_unit_interval(self, ("gamma",))
        require(is_number(self.learning_rate) and 0.0 < self.learning_rate <= 1.0,
                "learning_rate", self.learning_rate, "must be in (0, 1]")
        require(is_number(self.step_size_exponent) and 0.5 < self.step_size_exponent <= 1.0,
                "step_size_exponent", self.step_size_exponent, "must be in (0.5, 1]")
        check_ints(self, ("epsilon_decay_steps",))
        check_unit_interval(self, ("epsilon_start", "epsilon_end"))
        if self.epsilon_schedule == "exponential" and self.exploration != "boltzmann":
            for name in ("epsilon_start", "epsilon_end"):
                require(getattr(self, name) > 0, name, getattr(self, name),
                        "must be > 0 for an exponential schedule")
        for name in ("temperature_start", "temperature_end"):
            value = getattr(self, name)
            require(is_number(value) and value > 0, name, value, "must be > 0")
        require(is_number(self.initial_q), "initial_q", self.initial_q, "must be a number")


@dataclass(frozen=True)
class TDRunConfig:
    """How long a tabular run is, per seed.

    Attributes:
      total_steps: env steps per seed, or None when counting episodes.
      num_episodes: episodes per seed, or None when counting env steps.
      num_evals: evaluation points, evenly spaced (must divide the budget).
      num_seeds: seeds trained at once with vmap (>= 1).
      seed: base seed; seed i uses the i-th split of PRNGKey(seed).
    """

    total_steps: int | None = None
    num_episodes: int | None = 500
    num_evals: int = 20
    num_seeds: int = 1
    seed: int = 0

    @property
    def budget(self) -> int:
        return self.total_steps if self.total_steps is not None else self.num_episodes

    @property
    def unit(self) -> str:
        return "steps" if self.total_steps is not None else "episodes"

    def validate(self) -> None:
        """Check every field; one-line ConfigError."""
        require((self.total_steps is None) != (self.num_episodes is None), "total_steps",
                self.total_steps, "give exactly one of total_steps and num_episodes")
        name = "total_steps" if self.total_steps is not None else "num_episodes"
        require(is_int(self.budget) and self.budget >= 1, name, self.budget,
                "must be an integer >= 1")
        check_ints(self, ("num_seeds",))
        check_ints(self, ("seed",), lowest=0)
        require(is_int(self.num_evals) and self.num_evals >= 1
                and self.budget % self.num_evals == 0, "num_evals", self.num_evals,
                f"must be an integer >= 1 that divides the budget ({self.budget} "
                f"{'env steps' if self.total_steps is not None else 'episodes'})")


def default_num_evals(budget: int, at_most: int = 20) -> int:
    """The largest divisor of ``budget`` that is <= ``at_most`` (evaluation points)."""
    return max(d for d in range(1, min(at_most, budget) + 1) if budget % d == 0)


@dataclass(frozen=True)
class GridworldConfig:
    """The lecture's GridWorld sequence (``qlearn.experiment.tabular_run.run_gridworld``).

    Attributes:
      size: N for an N x N grid, start top-left, goal bottom-right (>= 2).
      slip_prob: probability of slipping sideways, in [0, 1).
      gamma: discount in [0, 1] (1 fails on the "always right" start).
      num_episodes: Q-learning episodes per seed (>= 1).
      num_seeds: seeds of the learning runs (>= 1).
      epsilon: epsilon of the epsilon-greedy runs, in (0, 1].
      learning_rate: constant step size alpha, in (0, 1].
      seed: base seed of the learning runs.
    """

    size: int = 5
    slip_prob: float = 0.0
    gamma: float = 0.9
    num_episodes: int = 200
    num_seeds: int = 8
    epsilon: float = 0.5
    learning_rate: float = 0.5
    seed: int = 0


def validate_gridworld(config: GridworldConfig) -> None:
    """Raises ConfigError (one line naming the field) for a bad option."""
    checks = [("size", config.size >= 2, "must be an integer >= 2"),
              ("slip_prob", 0.0 <= config.slip_prob < 1.0, "must be in [0, 1)"),
              ("gamma", 0.0 <= config.gamma <= 1.0, "must be in [0, 1]"),
              ("epsilon", 0.0 < config.epsilon <= 1.0, "must be in (0, 1]"),
              ("learning_rate", 0.0 < config.learning_rate <= 1.0, "must be in (0, 1]"),
              ("num_episodes", config.num_episodes >= 1, "must be an integer >= 1"),
              ("num_seeds", config.num_seeds >= 1, "must be an integer >= 1")]
    for field, ok, allowed in checks:
        if not ok:
            raise ConfigError(field, getattr(config, field), allowed)
