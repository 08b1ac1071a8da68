"""Many trials of a sweep as one compiled run: ``SweepGroupTrainer``.

The trials of a group share every static field (shapes, counts, network, algorithm,
the whole TrainConfig) and differ only in the float fields of their agent configs, which
every compiled program takes as traced arguments (``qlearn.core.hyperparams``). The group
is a JAX-native run of ``num_trials * seeds`` vmapped seeds whose hyperparams have a
leading axis too (one value per seed): seed ``s`` of trial ``t`` is seed
``t * seeds + s`` of the group, and its key is the key of seed ``s`` of a one-trial run
(``seeding.seed_keys(seed, seeds)``, tiled over the trials), so every trial starts from
the random numbers the per-trial backend gives it. What a seed computes depends only on
its own state, key and hyperparams, so a trial's course does not depend on the values of
the other trials in its group (tests/test_sweep_vmap.py).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from qlearn.agents.registry import traced_hyperparams
from qlearn.core import seeding
from qlearn.loops.jax_native import JaxNativeTrainer, validate
from qlearn.loops.train_config import TrainConfig

# config.json's entry of a group run (what makes its programs and checkpoints its own)
GROUP_ENTRY = "sweep_group"


class SweepGroupTrainer(JaxNativeTrainer):
    """The trials ``agent_configs`` (validated, equal in every non-float field) x
    ``train_config.num_seeds`` seeds, trained as one run of ``len(agent_configs) *
    num_seeds`` seeds with per-seed hyperparams (``hyperparams_axis = 0``)."""

    hyperparams_axis = 0

    def __init__(self, agent_configs, train_config: TrainConfig):
        agent_configs = list(agent_configs)
        self.num_trials = len(agent_configs)
        self.seeds_per_trial = train_config.num_seeds
        super().__init__(agent_configs[0], dataclasses.replace(
            train_config, num_seeds=self.num_trials * self.seeds_per_trial))
        if self._program_key is not None:  # other axes, other keys: other programs
            self._program_key += repr((GROUP_ENTRY, self.num_trials, self.seeds_per_trial))
        per_trial = [traced_hyperparams(config) for config in agent_configs]
        values = {name: [float(np.float32(trial[name])) for trial in per_trial]
                  for name in per_trial[0]}
        self.hyperparams = {name: jnp.asarray(np.repeat(np.asarray(v, np.float32),
                                                        self.seeds_per_trial))
                            for name, v in values.items()}
        self.extra_config = {GROUP_ENTRY: {"num_trials": self.num_trials,
                                           "seeds_per_trial": self.seeds_per_trial,
                                           "hyperparams": values}}

    def _seed_keys(self, seed):
        return jnp.tile(seeding.seed_keys(seed, self.seeds_per_trial), (self.num_trials, 1))

    def trial_seeds(self, trial: int) -> slice:
        """The group's seeds of trial ``trial`` (its position in the group)."""
        return slice(trial * self.seeds_per_trial, (trial + 1) * self.seeds_per_trial)

    def evaluate_params(self, params, seed: int):
        keys = jnp.tile(seeding.seed_keys(seed, self.seeds_per_trial), (self.num_trials, 1))
        program = self._over_seeds(self.evaluate, (0, 0, 0))
        return jax.device_get(jax.jit(program)(params, keys, self.hyperparams))


def make_group_trainer(agent_configs, train_config: TrainConfig) -> SweepGroupTrainer:
    """Validate every trial's configs and build the group's run."""
    for config in agent_configs:
        validate(config, train_config)
    return SweepGroupTrainer(agent_configs, train_config)
