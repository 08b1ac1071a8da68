"""The two interfaces of a training run, in one place: what an agent provides (``Agent``,
with ``ReplayAgent`` and ``OnPolicyAgent``) and what a loop provides (``Trainer``, with the
one chunk-by-chunk ``run``).

An agent is a frozen config (which validates itself) plus pure functions over an explicit
state (a pytree with a ``params`` field); loops call only the methods of ``Agent`` and
read only the algorithm's registry row and option protocols
(``qlearn.agents.algorithms``). A new way of learning (its own targets, its own data) is
a new agent and one row; a new meaning of a Q-network's outputs (a distribution, say) is
a value head of DQN (``qlearn.core.value_heads``) and a config that picks it, as Rainbow's
parts are DQN options; never a copy of a loop (docs/guide/adding-an-algorithm.md). Float hyperparameters arrive at
call time as a dict of traced float32 scalars (``qlearn.agents.registry
.traced_hyperparams``); shapes and counts come from the config. Agents are built for an
env's action space by ``qlearn.agents.registry.build_agent``, the same for every loop.

A loop is a ``Trainer``: ``qlearn.loops.jax_native.JaxNativeTrainer`` (gymnax, compiled),
``qlearn.loops.host.HostTrainer`` (Gymnasium) and ``qlearn.distributed.apex.ApexTrainer``
(actors on Ray). The driver (``qlearn.experiment.driver``) runs any of them. Counts are in
environment steps.
"""

from __future__ import annotations

import abc
import time
from typing import Any, Callable, Protocol

import jax
import numpy as np
from flax import struct

from qlearn.agents.algorithms import algorithm_of
from qlearn.agents.registry import traced_hyperparams
from qlearn.loops.skeleton import (Bookkeeping, IterationSizes, chunk_limit, chunk_plans,
                                   final_step, iteration_sizes, next_chunk)


class Agent(Protocol):
    """The methods every loop calls. Shapes: B is a batch of observations or transitions.
    An agent is also a ``ReplayAgent`` or an ``OnPolicyAgent`` (below)."""

    def init(self, key, example_obs, hyperparams) -> Any:
        """A fresh agent state (parameters, target parameters, optimiser state, ...)
        for one seed; ``example_obs``: one unbatched observation."""

    def act(self, state, hyperparams, key, obs, step):
        """Exploratory actions [B, ...] for obs [B, *obs_shape] at ``step`` env steps,
        and their behaviour probabilities [B] (NaN where there is no probability)."""

    def greedy(self, params, obs, key, hyperparams):
        """Greedy actions [B, ...] and their values [B] (the held-out "max-Q")."""

    def update(self, state, hyperparams, batch):
        """One gradient step. Returns (new state, stats): stats holds the batch's mean
        "loss" and mean |TD error| "abs_td" (``skeleton.UPDATE_STATS``)."""

    def learning_rate(self, state, hyperparams):
        """The step size the next gradient step applies (a decaying one's current value)."""

    def exploration_parameter(self, hyperparams, step):
        """The exploration rate (epsilon, or a temperature) at ``step`` env steps."""

    def example_action(self):
        """One unbatched action, shaped and typed as replay stores it."""

    def random_actions(self, key, n: int):
        """``n`` actions drawn uniformly from the action space."""


class ReplayAgent(Agent, Protocol):
    """An agent that learns from replay with a target network (DQN, QT-Opt)."""

    def sample(self, buffer, key, stride: int):
        """A batch for ``update`` from replay; ``stride``: slots between consecutive
        steps of one env (the number of envs adding in lock-step)."""

    def update_target(self, state, hyperparams):
        """The target update (hard copy or Polyak averaging, by ``tau``)."""


class OnPolicyAgent(Agent, Protocol):
    """An agent that learns from its own rollouts, without replay or target network
    (PQN; its loop part is ``qlearn.loops.rollout``)."""

    def targets(self, params, hyperparams, rollout):
        """The regression target of every step of a rollout ([T, N] arrays), from the
        parameters that collected it."""


@struct.dataclass
class View:
    """What a run's callback sees after every chunk, with a leading seed axis: the
    agent's state, the bookkeeping (best parameters, ...) and the env step count."""

    agent: Any
    book: Bookkeeping
    step: jax.Array  # [num_seeds] int32


class Trainer(abc.ABC):
    """A training loop: what the driver (``qlearn.experiment.driver``) and the API call.

    Subclasses set ``agent_config``, ``train_config``, ``agent`` (``qlearn.agents``),
    ``sizes`` (``IterationSizes``) and ``hyperparams`` (the config's traced floats), and
    provide the abstract methods. ``resumable`` says whether ``state_template`` exists
    (a run's whole state can be checkpointed and continued: ``checkpoint_tree``,
    ``restore_state``).
    """

    resumable = False
    # chunks sized from their measured wall time (``skeleton.chunk_limit``); a loop whose
    # chunk time is not its own (Ape-X: the actors') keeps the fixed plan
    paced = True
    extra_config: dict = {}  # more top-level entries of config.json (read only)
    agent_config: Any
    train_config: Any
    agent: Any
    sizes: IterationSizes
    hyperparams: dict

    def _set_up(self, agent_config, train_config, agent, sizes=None) -> None:
        self.agent_config, self.train_config, self.agent = agent_config, train_config, agent
        self.sizes = iteration_sizes(agent_config, train_config.num_envs) if sizes is None \
            else sizes
        self.hyperparams = traced_hyperparams(agent_config)

    @property
    def final_step(self) -> int:
        """The env step the run ends at (``skeleton.final_step``); a loop whose chunks
        may overshoot their plan (Ape-X) ends at or past it."""
        return final_step(self.train_config, self.sizes.iteration_steps)

    def chunk_plans(self, step: int) -> list[tuple[int, int, bool]]:
        """The chunks of the run from ``step`` on (``skeleton.chunk_plans``)."""
        return chunk_plans(self.train_config, self.sizes.iteration_steps, step)

    @abc.abstractmethod
    def init_state(self, hyperparams):
        """A fresh state of every seed of the run."""

    @abc.abstractmethod
    def run_chunk(self, state, hyperparams, plan):
        """Run one chunk of ``chunk_plans``: its iterations, then an evaluation if due.
        Returns (state, metrics: numpy arrays of shape [num_seeds])."""

    @abc.abstractmethod
    def view(self, state) -> View:
        """The state as the run's callback sees it (leading seed axis)."""

    @abc.abstractmethod
    def evaluate_params(self, params, seed: int) -> np.ndarray:
        """Greedy returns [num_seeds, num_eval_episodes] of stacked parameters."""

    @abc.abstractmethod
    def params_template(self):
        """Shapes and dtypes of the stacked ([num_seeds, ...]) parameters of this run."""

    def state_template(self, folder=None):
        """Shapes and dtypes of a checkpoint's tree (resumable loops only); ``folder``
        as in ``checkpoint_tree``."""
        raise NotImplementedError(f"{type(self).__name__} runs cannot resume")

    def checkpoint_tree(self, state, folder=None):
        """The tree a checkpoint file stores for ``state`` (resumable loops only).

        ``folder``: the run folder's checkpoints directory, where a loop may keep large
        parts (the host loop's replay, written incrementally) beside the file, or None
        (everything in the tree). Default: the state itself."""
        return state

    def restore_state(self, tree, folder=None):
        """The state of a checkpoint's tree loaded with ``state_template(folder)``, to
        pass to ``run``. Default: the tree itself."""
        return tree

    def close(self) -> None:
        """Release environments and processes."""

    def run(self, on_chunk: Callable[[Any, dict], None] | None = None, hyperparams=None,
            state=None):
        """Train chunk by chunk: the one place a run's chunks are driven.

        Args:
          on_chunk: called after every chunk with the state (``view`` gives its
            parameters and bookkeeping with a seed axis) and the chunk's metrics (numpy
            arrays [num_seeds]); it may raise to stop the run.
          hyperparams: traced floats (default: the config's).
          state: a state to continue from (a resumed checkpoint; resumable loops only).
        Returns:
          (final state, list of every chunk's metrics).
        """
        hyperparams = self.hyperparams if hyperparams is None else hyperparams
        if state is None:
            state = self.init_state(hyperparams)
        elif not self.resumable:
            raise ValueError(f"{type(self).__name__} cannot continue from a saved state")
        # a paced run's first chunk is one iteration: its time (compile included) sizes
        # the next, so a signal never waits for a long first chunk. Learning changes the
        # pace, so a chunk also ends where it starts and the next is one iteration again.
        one = self.sizes.iteration_steps
        starts = self.agent_config.learning_starts if self.paced and algorithm_of(
            self.agent_config).replay else 0
        history, limit = [], one if self.paced else None
        step = int(np.asarray(jax.device_get(self.view(state).step))[0])
        while step < self.train_config.total_steps:
            plan = next_chunk(self.train_config, one, step, limit, stop_at=starts)
            began = time.perf_counter()
            state, metrics = self.run_chunk(state, hyperparams, plan)
            end = plan[0] + plan[1] * one
            if self.paced:
                limit = one if step < starts <= end else chunk_limit(
                    one, plan[1], time.perf_counter() - began)
            history.append(metrics)
            if on_chunk is not None:
                on_chunk(state, metrics)
            step = end
        return state, history
