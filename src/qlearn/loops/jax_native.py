"""The whole training run on JAX-native (gymnax) environments as one compiled program.

``make_trainer(agent_config, train_config)`` returns a ``JaxNativeTrainer``;
``trainer(key)`` runs every chunk in one ``lax.scan`` and ``jax.jit(jax.vmap(trainer))``
trains many seeds at once. ``trainer.init`` and ``trainer.chunk`` expose the same run in
pieces (one seed; ``run_chunk`` is the jitted chunk of all seeds that ``Trainer.run``
drives, vmapped over them, or unbatched for one: ``skeleton.over_seeds``), so a host
driver can update a progress bar, write metrics and checkpoint between chunks. The
bookkeeping (chunk plan, evaluation metrics, best parameters, gradient-step scan) is
``qlearn.loops.skeleton``'s; what is here is where the gymnax envs step.

Structure of one iteration (``num_envs * collect_steps`` env steps):
  collect ``collect_steps`` vectorised steps with the exploration policy -> replay add ->
  (after ``learning_starts``) ``num_gradient_steps`` gradient steps per ``train_period``
  env steps -> target update when the step counter crosses a multiple of
  ``target_update_period``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from qlearn.agents.algorithms import algorithm_of
from qlearn.agents.registry import build_agent
from qlearn.core import seeding
from qlearn.diagnostics.overestimation import overestimation
from qlearn.envs import registry, sources, spaces
from qlearn.errors import require
from qlearn.loops import interfaces, offline, program_cache, rollout, skeleton
from qlearn.loops.train_config import TrainConfig
from qlearn.replay import dataset, prioritized, uniform


def validate(agent_config, train_config: TrainConfig, env=None, env_params=None):
    """Check both configs for this loop before anything is compiled; ConfigError.

    With ``env`` (a gymnax environment object) the id in ``train_config.env`` is only a
    label and the object's action space is checked instead. Returns (env, env_params).
    """
    run = train_config
    if env is None:
        require(isinstance(run.env, str) and (run.env in registry.known_ids()
                                              or sources.builds_gymnax(run.env)), "env",
                run.env, f"unknown environment; allowed: {', '.join(registry.known_ids())}, "
                "or module:name of a gymnax env, its class or a factory")
    run.validate()
    require(run.eval_epsilon == 0, "eval_epsilon", run.eval_epsilon,
            "must be 0 on the jax_native loop (greedy evaluation); use --loop host")
    require(not run.terminal_on_life_loss, "terminal_on_life_loss", run.terminal_on_life_loss,
            "is for Atari on the host loop; must be false here")
    agent_config.validate()
    row = algorithm_of(agent_config)
    require(not run.offline or row.offline, "offline", run.offline,
            f"{row.title} learns from its own rollouts; offline learning needs a replay "
            f"agent (dqn, qt_opt)")
    require(not (run.offline and agent_config.prioritized_replay),
            "prioritized_replay", True, "is for online runs; must be false with offline")
    skeleton.validate_sizes(agent_config, run)
    label_only = env is not None
    if env is None:
        env, env_params = registry.make(run.env, run.repeat_action_probability)
    agent = build_agent(agent_config, spaces.from_gymnax(env, env_params), run.env)
    if run.offline:
        arrays, header = dataset.load(run.offline)
        offline.check_dataset(run, agent, arrays, header,
                              env.observation_space(env_params).shape, label_only)
    return env, env_params


@struct.dataclass
class JaxNativeState:
    """Everything the run carries from one iteration to the next (per seed)."""

    agent: Any  # the agent's state (dqn.DQNState, qt_opt.QTOptState)
    buffer: uniform.ReplayBuffer
    env_state: Any
    obs: jax.Array  # [num_envs, *obs_shape]
    key: jax.Array
    step: jax.Array  # env steps so far (int32)
    episode_return: jax.Array  # [num_envs] running return of the current episodes
    book: skeleton.Bookkeeping
    # ez_greedy's options (held actions, steps left: [num_envs] int32 each); else None
    option: Any = None


class JaxNativeTrainer(interfaces.Trainer):
    """A compiled-friendly run of any agent (``qlearn algos``) on a gymnax environment; see the
    module docstring. Configs must be validated (``validate``; ``make_trainer`` does)."""

    resumable = True
    # vmap axis of the hyperparams in the programs of every seed: None (shared by the
    # seeds); 0 in a sweep group (``qlearn.loops.sweep_group``: one value per seed)
    hyperparams_axis = None

    def __init__(self, agent_config, train_config: TrainConfig, env=None, env_params=None):
        # what the traced programs close over, for qlearn.loops.program_cache: the configs
        # (the seed only picks the keys, which are arguments). An env object, an env
        # registered at run time or a dataset cannot be named so: those runs always trace.
        named = env is None and not train_config.offline and registry.built_in(train_config.env)
        self._program_key = (repr((agent_config, dataclasses.replace(train_config, seed=0)))
                             if named else None)
        if env is None:
            env, env_params = registry.make(train_config.env,
                                            train_config.repeat_action_probability)
        self.env, self.env_params = env, env_params
        self.observation_shape = tuple(env.observation_space(env_params).shape)
        sizes = skeleton.iteration_sizes(agent_config, train_config.num_envs)
        total_updates = skeleton.total_updates(agent_config, train_config, sizes)
        self._set_up(agent_config, train_config,
                     build_agent(agent_config, spaces.from_gymnax(env, env_params),
                                 train_config.env, total_updates, train_config.total_steps),
                     sizes)
        # on-policy agents (PQN) learn from their own rollouts: no replay, no target
        self.on_policy = not algorithm_of(agent_config).replay
        self._ez_greedy = agent_config.exploration == "ez_greedy"
        self.offline = bool(train_config.offline)
        self.dataset, header = dataset.load(train_config.offline) if self.offline else (None, {})
        # slots between consecutive steps of one env in replay (n-step windows)
        self.replay_stride = header.get("num_envs", train_config.num_envs)
        self.plans = self.chunk_plans(0)
        self.num_chunks = len(self.plans)
        self._run_chunk = self._init = None

    # ----- environment helpers ------------------------------------------------------
    def _reset(self, key, n):
        return jax.vmap(self.env.reset, in_axes=(0, None))(jax.random.split(key, n),
                                                            self.env_params)

    def _step(self, key, env_state, actions):
        keys = jax.random.split(key, actions.shape[0])
        return jax.vmap(self.env.step, in_axes=(0, 0, 0, None))(
            keys, env_state, actions, self.env_params)

    def _collect_heldout(self, key):
        """Observations visited by a uniform random policy (Mnih et al. 2013's held-out set)."""
        n_envs = self.train_config.num_envs
        n_steps = -(-self.train_config.num_heldout_states // n_envs)
        key, reset_key = jax.random.split(key)
        obs, env_state = self._reset(reset_key, n_envs)

        def step(carry, step_key):
            obs, env_state = carry
            act_key, env_key = jax.random.split(step_key)
            actions = self.agent.random_actions(act_key, n_envs)
            next_obs, env_state, *_ = self._step(env_key, env_state, actions)
            return (next_obs, env_state), obs

        _, visited = jax.lax.scan(step, (obs, env_state), jax.random.split(key, n_steps))
        visited = visited.reshape((-1,) + visited.shape[2:])
        return visited[: self.train_config.num_heldout_states]

    # ----- the run -------------------------------------------------------------------
    def init(self, key, hyperparams=None) -> JaxNativeState:
        """Fresh state for one seed: parameters, empty replay, reset envs, held-out set."""
        hyperparams = self.hyperparams if hyperparams is None else hyperparams
        key, agent_key, reset_key, heldout_key = jax.random.split(key, 4)
        obs, env_state = self._reset(reset_key, self.train_config.num_envs)
        agent_state = self.agent.init(agent_key, obs[0], hyperparams)
        if self.offline:
            buffer, heldout_obs = offline.dataset_buffer(
                self.dataset, hyperparams["gamma"], self.train_config.num_heldout_states)
        else:
            example = uniform.Transition(
                obs=obs[0], action=self.agent.example_action(), reward=jnp.float32(0),
                discount=jnp.float32(0), next_obs=obs[0], action_prob=jnp.float32(0),
                last=jnp.bool_(False))
            if self.on_policy:
                buffer = ()
            elif self.agent_config.prioritized_replay:
                buffer = prioritized.init(example, self.agent_config.buffer_size,
                                          (self.agent_config.n_step - 1) * self.replay_stride)
            else:
                buffer = uniform.init(example, self.agent_config.buffer_size)
            heldout_obs = self._collect_heldout(heldout_key)
        no_option = jnp.zeros((self.train_config.num_envs,), jnp.int32)
        state = JaxNativeState(
            agent=agent_state, buffer=buffer, env_state=env_state, obs=obs, key=key,
            step=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros((self.train_config.num_envs,), jnp.float32),
            book=skeleton.new_bookkeeping(agent_state.params, heldout_obs),
            option=(no_option, no_option) if self._ez_greedy else None)
        # no weakly typed leaf (gymnax resets each env's time, and MountainCar's velocity,
        # to Python numbers): a chunk returns MountainCar's velocity strongly typed, and a
        # weak leaf in the first chunk's input made the chunk program compile twice
        return jax.tree.map(lambda x: jnp.asarray(x, x.dtype), state)

    def env_step(self, hyperparams, state: JaxNativeState):
        """One step of every env with the exploration policy: (state with the envs,
        key, step count and finished episodes moved on, the transitions [num_envs] with
        their PRE-reset next observations)."""
        key, act_key, env_key = jax.random.split(state.key, 3)
        option = state.option
        if self._ez_greedy:
            actions, action_probs, option = self.agent.act_with_option(
                state.agent, hyperparams, act_key, state.obs, state.step, option)
        else:
            actions, action_probs = self.agent.act(state.agent, hyperparams, act_key,
                                                   state.obs, state.step)
        next_obs, env_state, reward, terminated, truncated, info = self._step(
            env_key, state.env_state, actions)
        reward = reward.astype(jnp.float32)
        discount = hyperparams["gamma"] * (1.0 - terminated.astype(jnp.float32))
        done = jnp.logical_or(terminated, truncated)
        transition = uniform.Transition(
            obs=state.obs, action=actions, reward=reward, discount=discount,
            next_obs=info["final_observation"], action_prob=action_probs, last=done)
        episode_return = state.episode_return + reward
        if option is not None:  # a new episode starts without an option
            option = (option[0], jnp.where(done, 0, option[1]))
        state = state.replace(
            env_state=env_state, obs=next_obs, key=key, option=option,
            step=state.step + self.train_config.num_envs,
            episode_return=jnp.where(done, 0.0, episode_return),
            book=skeleton.count_episodes(state.book,
                                         jnp.sum(jnp.where(done, episode_return, 0.0)),
                                         jnp.sum(done)))
        return state, transition

    def _vector_step(self, hyperparams, state: JaxNativeState) -> JaxNativeState:
        state, transition = self.env_step(hyperparams, state)
        add = prioritized.add if prioritized.is_prioritized(state.buffer) else uniform.add
        return state.replace(buffer=add(state.buffer, transition))

    def _sample(self, buffer, key, beta):
        """A batch from replay (a prioritised one draws with importance exponent beta)."""
        if beta is None:
            return self.agent.sample(buffer, key, self.replay_stride)
        return self.agent.sample(buffer, key, self.replay_stride, beta)

    def _learn(self, hyperparams, state: JaxNativeState) -> JaxNativeState:
        key, learn_key = jax.random.split(state.key)
        updates = self.sizes.updates_per_iteration
        agent_state, buffer, sums = skeleton.replay_gradient_steps(
            self.agent, state.agent, state.buffer, hyperparams,
            jax.random.split(learn_key, updates), self._sample, state.step)
        return state.replace(agent=agent_state, key=key, buffer=buffer,
                             book=skeleton.count_losses(state.book, sums, updates))

    def _iteration(self, hyperparams, state: JaxNativeState, step_before) -> JaxNativeState:
        """One collection window, its gradient steps and a due target update.

        ``step_before`` is the env step count at the start, as an unbatched scalar (equal
        to state.step for every seed), so the conditions below stay real branches.
        """
        step_after = step_before + self.sizes.iteration_steps
        if self.on_policy:  # PQN: a rollout and its minibatch epochs, no replay or target
            return rollout.iteration(self, hyperparams, state)
        if self.offline:  # no collection: learn from the dataset from the start
            state = self._learn(hyperparams,
                                state.replace(step=state.step + self.sizes.iteration_steps))
        else:
            state = jax.lax.fori_loop(0, self.sizes.collect_steps,
                                      lambda _, s: self._vector_step(hyperparams, s), state)
            state = jax.lax.cond(step_after >= self.agent_config.learning_starts,
                                 lambda s: self._learn(hyperparams, s), lambda s: s, state)
        agent_state = skeleton.update_target_if(
            self.agent, state.agent, hyperparams,
            skeleton.crossed(step_before, step_after, self.agent_config.target_update_period))
        return state.replace(agent=agent_state)

    def _greedy_rollout(self, params, key, record: bool, hyperparams=None):
        """Run ``num_eval_episodes`` greedy episodes to their end (or the time limit).

        Returns the undiscounted returns [episodes] and, with ``record``, the trajectory
        (q_taken, rewards, alive: [limit, episodes]; truncated: [episodes]).
        """
        hyperparams = self.hyperparams if hyperparams is None else hyperparams
        n = self.train_config.num_eval_episodes
        key, reset_key = jax.random.split(key)
        obs, env_state = self._reset(reset_key, n)
        limit = self.env_params.max_steps_in_episode
        rows = limit if record else 0
        trajectory = {"q_taken": jnp.zeros((rows, n), jnp.float32),
                      "rewards": jnp.zeros((rows, n), jnp.float32),
                      "alive": jnp.zeros((rows, n), bool),
                      "truncated": jnp.zeros((n,), bool)}

        def cond(carry):
            _, _, done, _, _, t, _ = carry
            return jnp.logical_and(jnp.logical_not(jnp.all(done)), t < limit)

        def body(carry):
            obs, env_state, done, returns, key, t, trajectory = carry
            key, step_key, greedy_key = jax.random.split(key, 3)
            actions, q_taken = self.agent.greedy(params, obs, greedy_key, hyperparams)
            obs, env_state, reward, terminated, truncated, _ = self._step(step_key, env_state,
                                                                           actions)
            reward = jnp.where(done, 0.0, reward.astype(jnp.float32))
            if record:
                trajectory = {
                    "q_taken": trajectory["q_taken"].at[t].set(q_taken),
                    "rewards": trajectory["rewards"].at[t].set(reward),
                    "alive": trajectory["alive"].at[t].set(~done),
                    "truncated": trajectory["truncated"] | (~done & truncated & ~terminated),
                }
            done = done | terminated | truncated
            return obs, env_state, done, returns + reward, key, t + 1, trajectory

        carry = (obs, env_state, jnp.zeros((n,), bool), jnp.zeros((n,), jnp.float32), key, 0,
                 trajectory)
        carry = jax.lax.while_loop(cond, body, carry)
        return carry[3], carry[6]

    def evaluate(self, params, key, hyperparams=None):
        """Undiscounted returns of ``num_eval_episodes`` greedy episodes of one seed's
        parameters. Returns [episodes]."""
        return self._greedy_rollout(params, key, False, hyperparams)[0]

    def _evaluate_and_reset(self, state: JaxNativeState, hyperparams):
        """Greedy evaluation, held-out max-Q and the skeleton's evaluation bookkeeping."""
        key, eval_key, heldout_key = jax.random.split(state.key, 3)
        record = self.train_config.diagnose_overestimation
        params = state.agent.params
        returns, trajectory = self._greedy_rollout(params, eval_key, record, hyperparams)
        _, heldout_q = self.agent.greedy(params, state.book.heldout_obs, heldout_key,
                                         hyperparams)
        book, metrics = skeleton.close_evaluation(state.book, params, returns, heldout_q)
        if record:
            metrics.update(overestimation(trajectory["q_taken"], trajectory["rewards"],
                                          trajectory["alive"], trajectory["truncated"],
                                          hyperparams["gamma"]))
        return state.replace(key=key, book=book), metrics

    def _skip_evaluation(self, state: JaxNativeState, hyperparams):
        return state, skeleton.skipped_metrics()

    def chunk(self, state: JaxNativeState, hyperparams, plan):
        """Run one chunk of ``chunk_plans`` for one seed: its iterations, then a greedy
        evaluation if due.

        Args:
          state: the state, whose step must equal the plan's start step.
          hyperparams: traced floats (``qlearn.agents.registry.traced_hyperparams``).
          plan: (start step, number of iterations, evaluate?) from ``chunk_plans``;
            traced scalars, so every chunk reuses one compiled program.
        Returns:
          (state, metrics): metrics["evaluated"] says whether this chunk evaluated (the
          evaluation metrics are NaN otherwise); metrics["finite"] is False once the loss
          or any parameter is NaN or infinite.
        """
        start, num_iterations, evaluate = plan
        before = skeleton.update_totals(state.book)
        state = jax.lax.fori_loop(
            0, num_iterations,
            lambda i, s: self._iteration(hyperparams, s, start + i * self.sizes.iteration_steps),
            state)
        finite = skeleton.all_finite(state.book.loss_sum, state.agent.params)
        training = skeleton.training_metrics(before, state.book)
        state, metrics = jax.lax.cond(evaluate, self._evaluate_and_reset,
                                      self._skip_evaluation, state, hyperparams)
        metrics.update(training, step=state.step, evaluated=jnp.asarray(evaluate),
                       finite=finite,
                       epsilon=self.agent.exploration_parameter(hyperparams, state.step),
                       learning_rate=self.agent.learning_rate(state.agent, hyperparams))
        return state, metrics

    def __call__(self, key, hyperparams=None):
        """The whole run of one seed as one scan over chunks. Returns (final state,
        metrics [num_chunks])."""
        hyperparams = self.hyperparams if hyperparams is None else hyperparams
        plans = tuple(jnp.asarray(column) for column in zip(*self.plans))
        return jax.lax.scan(lambda s, plan: self.chunk(s, hyperparams, plan),
                            self.init(key, hyperparams), plans)

    # ----- the skeleton's Trainer interface (every seed at once) ----------------------
    def _over_seeds(self, fn, in_axes):
        return skeleton.over_seeds(fn, self.train_config.num_seeds, in_axes)

    def _seed_keys(self, seed):
        """The key of every seed from the base seed (traced)."""
        return seeding.seed_keys(seed, self.train_config.num_seeds)

    def _init_program(self):
        """The init of every seed, from the base seed (an int32 scalar): the seeds' keys
        are split inside the program, not by eager ops that would compile on their own."""
        if self._init is None:
            init = self._over_seeds(self.init, (0, self.hyperparams_axis))
            self._init = program_cache.cached_jit(
                lambda seed, hyperparams: init(self._seed_keys(seed), hyperparams),
                "init", self._program_key, compiler_options=skeleton.RUN_ONCE_COMPILER_OPTIONS)
        return self._init

    def _chunk_program(self):
        if self._run_chunk is None:
            self._run_chunk = program_cache.cached_jit(
                self._over_seeds(self.chunk, (0, self.hyperparams_axis, None)), "chunk",
                self._program_key,
                donate_argnums=0)
        return self._run_chunk

    def init_state(self, hyperparams) -> JaxNativeState:
        """The fresh state. The init and the chunk compile on background threads
        (``program_cache``'s ``compile_ahead``), the chunk's trace beside the init's
        compile, so a cold run starts sooner (figures: the benchmarks page)."""
        seed, init = np.int32(self.train_config.seed), self._init_program()
        init.compile_ahead(seed, hyperparams)
        self._chunk_program().compile_ahead(init.shapes(seed, hyperparams), hyperparams,
                                            self._plan_arrays((0, 1, True)))
        return init(seed, hyperparams)

    @staticmethod
    def _plan_arrays(plan):
        """The plan as NumPy scalars: the call converts them, no eager op compiles."""
        start, num_iterations, evaluate = plan
        return np.int32(start), np.int32(num_iterations), np.bool_(evaluate)

    def run_chunk(self, state, hyperparams, plan):
        state, metrics = self._chunk_program()(state, hyperparams, self._plan_arrays(plan))
        return state, jax.device_get(metrics)

    def view(self, state: JaxNativeState) -> interfaces.View:
        return interfaces.View(agent=state.agent, book=state.book, step=state.step)

    def evaluate_params(self, params, seed: int):
        keys = jax.random.split(jax.random.PRNGKey(seed), self.train_config.num_seeds)
        return jax.device_get(jax.jit(self._over_seeds(self.evaluate, (0, 0)))(params, keys))

    def state_template(self, folder=None):
        """Shapes and dtypes of the vmapped state of every seed (nothing computed; the
        whole state is in the checkpoint file, whatever ``folder``), from the program
        ``init_state`` runs, so that asking first costs no second trace."""
        return self._init_program().shapes(np.int32(self.train_config.seed), self.hyperparams)

    def params_template(self):
        return self.state_template().agent.params


def make_trainer(agent_config, train_config: TrainConfig, env=None,
                 env_params=None) -> JaxNativeTrainer:
    """Validate both configs and build the run. ``make_trainer(...)(key)`` trains one seed.

    ``env``/``env_params``: an optional gymnax environment object to train on instead of
    the id ``train_config.env``.
    """
    env, env_params = validate(agent_config, train_config, env, env_params)
    return JaxNativeTrainer(agent_config, train_config, env, env_params)


def seed_keys(train_config: TrainConfig):
    """One distinct key per seed of the run (``qlearn.core.seeding.seed_keys``)."""
    return seeding.seed_keys(train_config.seed, train_config.num_seeds)
