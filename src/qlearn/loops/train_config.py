"""How a run is driven: ``TrainConfig``, shared by every loop, and its own checks."""

from __future__ import annotations

from dataclasses import dataclass

from qlearn.envs.atari import BACKENDS as ATARI_BACKENDS
from qlearn.errors import check_bools, check_ints, is_number, require

LOOPS = ("auto", "jax_native", "host")
# The most evaluations (and checkpoints) one run may have.
MAX_INTERVALS = 1_000_000
# Count fields of TrainConfig and the least value each allows.
_COUNTS = {"num_envs": 1, "total_steps": 1, "eval_period": 1, "checkpoint_period": 1,
           "keep_checkpoints": 1, "num_eval_episodes": 1, "num_heldout_states": 1,
           "num_seeds": 1, "seed": 0}


@dataclass(frozen=True)
class TrainConfig:
    """How a run is driven. Counts are in environment steps.

    Attributes:
      env: environment id (see ``qlearn.envs.registry.known_ids``; with the host loop,
        a Gymnasium id).
      loop: "jax_native" (gymnax ids, the whole run compiled), "host" (Gymnasium envs
        stepped on the host, ``qlearn.loops.host``) or "auto" (jax_native where gymnax
        or qlearn knows the id, else host).
      preset: the name of the preset (``qlearn.presets``) the configuration was built
        from, recorded for the reader; "" for none.
      repeat_action_probability: sticky actions (Machado et al. 2018): the probability
        that the environment repeats its previous action instead of the agent's, in
        [0, 1) (``qlearn.envs.sticky`` on gymnax; ALE's own option on Atari).
      atari_backend: host loop, Atari ids: who steps the vector envs: "native" (ale-py's
        own vector env, C++ threads, ``qlearn.envs.atari_vector``) or "gymnasium"
        (Gymnasium's wrappers in a sync vector env, ``qlearn.envs.atari``); the same
        preprocessing (the no-op start and episode-cap counts differ slightly: see the
        Atari guide). Ids or settings the native env cannot build use "gymnasium".
      terminal_on_life_loss: Atari on the host loop: a lost life ends the bootstrap
        (discount 0) for learning, without resetting the game (Mnih et al. 2015).
      eval_epsilon: host loop only: evaluation acts uniformly at random with this
        probability (Mnih et al. 2015 evaluated with 0.05); 0 is greedy.
      num_envs: parallel environments stepped together (>= 1).
      total_steps: env steps of the run, summed over the parallel envs. The run stops at
        the first iteration boundary at or past it (an iteration is
        num_envs * max(1, train_period // num_envs) env steps).
      eval_period: env steps between greedy evaluations: one fires at the first
        iteration boundary at or past each multiple of it, and one at the end.
      num_eval_episodes: greedy episodes per evaluation (>= 1). Every evaluation
        episode stops at the env's own step limit (gymnax's max_steps_in_episode, a
        Gymnasium spec's max_episode_steps, 108k frames on Atari), else after
        ``qlearn.loops.host.DEFAULT_EVAL_STEP_LIMIT`` (100k) steps, so no evaluation
        can run away.
      checkpoint_period: env steps between full checkpoints of the run (>= 1); like
        evaluations, one is due at the first iteration boundary at or past each multiple.
      keep_checkpoints: how many of the newest full checkpoints to keep (>= 1).
      num_heldout_states: states collected by a uniform random policy before learning,
        on which the mean max-Q is tracked (Mnih et al. 2013) (>= 1).
      diagnose_overestimation: at every evaluation, compare Q(s_t, a_t) with the
        discounted return really received (``qlearn.diagnostics.overestimation``).
      seed: base seed; seed i of a run uses the i-th split of PRNGKey(seed).
      num_seeds: seeds trained at once with vmap (>= 1).
      offline: path of a dataset (``qlearn.replay.dataset``) to learn from instead of
        collecting; "" (the default) collects online. Offline, replay holds exactly the
        dataset, no training env is ever stepped (evaluation still runs greedy episodes
        on the env), the held-out states are dataset observations, and the step counter
        counts the env steps an online run would have collected: every
        ``train_period`` of them is ``num_gradient_steps`` gradient steps, from the
        start (``learning_starts`` and ``buffer_size`` are not used).
    """

    env: str = "CartPole-v1"
    loop: str = "auto"
    preset: str = ""
    repeat_action_probability: float = 0.0
    atari_backend: str = "native"
    terminal_on_life_loss: bool = False
    eval_epsilon: float = 0.0
    num_envs: int = 16
    total_steps: int = 100_000
    eval_period: int = 2_000
    checkpoint_period: int = 20_000
    keep_checkpoints: int = 3
    num_eval_episodes: int = 20
    num_heldout_states: int = 512
    diagnose_overestimation: bool = False
    seed: int = 0
    num_seeds: int = 1
    offline: str = ""

    def validate(self) -> None:
        """Check this config's own fields (one-line ConfigError); the loop that runs it
        checks what depends on the environment and on the agent."""
        require(self.loop in LOOPS, "loop", self.loop, f"allowed: {', '.join(LOOPS)}")
        require(is_number(self.repeat_action_probability)
                and 0.0 <= self.repeat_action_probability < 1.0, "repeat_action_probability",
                self.repeat_action_probability, "must be in [0, 1)")
        require(self.atari_backend in ATARI_BACKENDS, "atari_backend", self.atari_backend,
                f"allowed: {', '.join(ATARI_BACKENDS)}")
        require(is_number(self.eval_epsilon) and 0.0 <= self.eval_epsilon <= 1.0,
                "eval_epsilon", self.eval_epsilon, "must be in [0, 1]")
        for name, lowest in _COUNTS.items():
            check_ints(self, (name,), lowest)
        for name in ("eval_period", "checkpoint_period"):  # the chunk plan is a host list
            require(self.total_steps // getattr(self, name) <= MAX_INTERVALS, name,
                    getattr(self, name), f"must be >= total_steps / {MAX_INTERVALS} "
                    f"({-(-self.total_steps // MAX_INTERVALS)}): at most {MAX_INTERVALS} "
                    f"{'evaluations' if name == 'eval_period' else 'checkpoints'} per run")
        check_bools(self, ("diagnose_overestimation", "terminal_on_life_loss"))
        require(isinstance(self.offline, str), "offline", self.offline,
                'must be a file path or ""')
        require(isinstance(self.preset, str), "preset", self.preset, "must be a preset name")
