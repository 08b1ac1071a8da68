"""DQN on any Gymnasium environment with discrete actions, and QT-Opt on any with a
box action space, stepped on the host.

The environments (``gymnasium.vector`` envs, or Atari with DQN's preprocessing: ale-py's
own vector env or Gymnasium's wrappers, ``TrainConfig.atari_backend``) run on the host;
everything else is compiled: batched acting is one jitted call per vector step, and at
the end of each collection window one jitted call adds the window to replay
(``qlearn.loops.host_replay``), runs its gradient steps and updates the target network
when due. Same agents, chunk plan, metrics and bookkeeping (``qlearn.loops.skeleton``) as
the JAX-native loop. ``collect_window`` is public: Ape-X's actors
(``qlearn.distributed``) collect with it.

Episode ends. Gymnasium 1.x vector envs reset a finished sub-env either in the same step
(``AutoresetMode.SAME_STEP``: the returned observation is the reset one and the final one
is in ``info["final_obs"]``) or at the next step (``NEXT_STEP``, Gymnasium's default: the
final observation is returned, and the next ``step`` ignores the action and returns the
reset observation with reward 0). Envs built here use SAME_STEP; a vector env given in
NEXT_STEP mode is handled too: its reset steps store no transition. Either way a stored
transition never bridges two episodes, its ``next_obs`` is the pre-reset observation,
and its discount is 0 only at a termination (a truncation bootstraps).

Counts are env steps: every vector step counts ``num_envs`` (a NEXT_STEP reset step
included). One seed per run (``num_seeds`` = 1).
"""

from __future__ import annotations


import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from qlearn.agents.algorithms import CONTINUOUS, algorithm_of
from qlearn.agents.registry import build_agent
from qlearn.core import seeding
from qlearn.envs import atari, gymnasium_vector, spaces
from qlearn.errors import ConfigError, require
from qlearn.loops import host_state, interfaces, skeleton
from qlearn.loops.host_replay import FrameReplay, UniformReplay
from qlearn.loops.host_state import HostState
from qlearn.loops.train_config import TrainConfig
from qlearn.networks.catalog import check_observation

# Gradient steps per window up to which they are traced in sequence rather than scanned:
# XLA on CPU copies the whole replay buffer into any loop that reads it (measured 0.3 s
# per call for a 50k-frame buffer, 6x the Nature CNN update), even a fully unrolled scan.
MAX_UNROLLED_UPDATES = 8
# Steps after which a greedy evaluation episode is cut when the env has no time limit.
DEFAULT_EVAL_STEP_LIMIT = 100_000


def validate(agent_config, train_config: TrainConfig, env=None) -> None:
    """Check both configs for the host loop; raises ConfigError (one line)."""
    run = train_config
    run.validate()
    agent_config.validate()
    row = algorithm_of(agent_config)
    require(row.host_loop, "loop", "host",
            f"{row.title} runs on the jax_native loop only (gymnax envs)")
    skeleton.validate_sizes(agent_config, run)
    require(not run.offline, "offline", run.offline, "is supported on the jax_native loop only")
    require(run.num_seeds == 1, "num_seeds", run.num_seeds, "must be 1 with the host loop")
    require(not run.diagnose_overestimation, "diagnose_overestimation", True,
            "is supported on the jax_native loop only")
    require(agent_config.exploration != "ez_greedy", "exploration",
            "ez_greedy", "is supported on the jax_native loop only (the host loop and "
            "Ape-X, which validates with it: --exploration epsilon_greedy)")
    probe = gymnasium_vector.env_factory(run.env if env is None else env,
                                         run.repeat_action_probability)()
    try:
        gymnasium_vector.check_env(probe, run.env)
        build_agent(agent_config, spaces.from_gymnasium(probe.action_space), run.env)
        network = agent_config.network  # ReplayOptions (QT-Opt: MLP critics on flat obs)
        problem = check_observation(network, probe.observation_space.shape)
        if problem:
            raise ConfigError("network", network, f"{problem} (env {run.env})")
    finally:
        probe.close()


def _host_counts(book: skeleton.Bookkeeping, evaluations: int) -> skeleton.Bookkeeping:
    """The bookkeeping with its accumulators as zero Python numbers: the host loop adds to
    them at every vector step, where a device scalar would cost a dispatch each time."""
    return book.replace(finished_return_sum=0.0, finished_count=0, loss_sum=0.0,
                        loss_count=0, abs_td_sum=0.0, evaluations=evaluations)


class HostTrainer(host_state.HostCheckpoints, interfaces.Trainer):
    """A replay agent's run (DQN and its variants, QT-Opt) on Gymnasium envs; see the
    module docstring.

    Args:
      agent_config: the validated agent config (``validate``).
      train_config: the validated ``TrainConfig`` (``validate``).
      env: None (use ``train_config.env``), a Gymnasium id or a callable returning a
        ``gymnasium.Env``.
      train_envs: optional ready vector env for training (any autoreset mode); evaluation
        still builds its own envs from ``env``.
      replay: "uniform" (``qlearn.replay.uniform``, whole observations), "frames"
        (``qlearn.replay.frames``, for [stack, height, width] uint8 frame stacks built by
        ``FrameStackObservation(padding_type="reset")``) or "auto" (frames for Atari).
      clip_rewards: learn from rewards clipped to [-1, 1] (Mnih et al. 2015); returns
        are always reported in raw score. None: for Atari ids only.
    """

    def __init__(self, agent_config, train_config: TrainConfig, env=None, train_envs=None,
                 replay: str = "auto", clip_rewards: bool | None = None):
        source = self.source = train_config.env if env is None else env
        self.factory = gymnasium_vector.env_factory(
            source, train_config.repeat_action_probability,
            atari_backend=train_config.atari_backend)
        self.is_atari = atari.is_atari(source)
        self.clip_rewards = self.is_atari if clip_rewards is None else clip_rewards
        self._train_envs = train_envs
        probe = self.factory()
        self.observation_shape = tuple(probe.observation_space.shape)
        self.observation_dtype = probe.observation_space.dtype
        self.action_space = probe.action_space
        sizes = skeleton.iteration_sizes(agent_config, train_config.num_envs)
        self._set_up(agent_config, train_config,
                     build_agent(agent_config, spaces.from_gymnasium(probe.action_space),
                                 train_config.env,
                                 skeleton.total_updates(agent_config, train_config, sizes),
                                 train_config.total_steps),
                     sizes)
        self.action_dtype = np.asarray(self.agent.example_action()).dtype  # as replay stores
        limit = getattr(probe.spec, "max_episode_steps", None) if probe.spec else None
        probe.close()
        if self.is_atari:
            limit = atari.MAX_EPISODE_FRAMES // atari.FRAME_SKIP
        self.eval_step_limit = limit or DEFAULT_EVAL_STEP_LIMIT
        self.replay = self._make_replay(replay)
        self._act = jax.jit(self._act_impl)
        self._greedy = jax.jit(self.agent.greedy)
        self._learn = jax.jit(self._learn_impl, donate_argnums=1, static_argnums=5)
        self.envs = None
        self.eval_envs = None
        self.replay_files = None  # the incremental replay store of a run folder

    def _make_replay(self, replay: str):
        c = self.agent_config
        if replay == "frames" or (replay == "auto" and self.is_atari):
            if algorithm_of(c).actions == CONTINUOUS:
                raise ConfigError("replay", replay, "frame replay stores discrete actions "
                                  "(DQN); use \"uniform\"")
            return FrameReplay(self.observation_shape[0], c.batch_size, c.n_step,
                               c.prioritized_replay)
        return UniformReplay(self.agent, self.train_config.num_envs)

    # ----- compiled pieces ---------------------------------------------------------------
    def _act_impl(self, agent_state, hyperparams, key, obs, step):
        key, act_key = jax.random.split(key)
        actions, probs = self.agent.act(agent_state, hyperparams, act_key, obs, step)
        return key, actions, probs

    def _learn_impl(self, agent_state, buffer, window, hyperparams, key, learn: bool,
                    update_target: bool, step=0):
        """Add a window, run its gradient steps (``learn``), update the target if due.

        ``learn`` is decided on the host from the step count and is static (two programs):
        a ``lax.cond`` around the gradient steps would make XLA copy the whole replay
        buffer into the conditional at every call. ``update_target`` is traced
        (``skeleton.update_target_if``): a static flag would compile the gradient steps
        twice.
        """
        buffer = self.replay.add_window(buffer, window, hyperparams["gamma"])
        key, learn_key = jax.random.split(key)
        sums = skeleton.zero_stats()
        if learn:
            agent_state, buffer, sums = skeleton.replay_gradient_steps(
                self.agent, agent_state, buffer, hyperparams,
                jax.random.split(learn_key, self.sizes.updates_per_iteration),
                self.replay.sample, step, MAX_UNROLLED_UPDATES)
        agent_state = skeleton.update_target_if(self.agent, agent_state, hyperparams,
                                                update_target)
        return agent_state, buffer, key, sums

    # ----- the run -----------------------------------------------------------------------
    def _seeds(self):
        """(train env seed, eval env seed, held-out rng seed), all from the run's seed."""
        return [int(s) for s in np.random.SeedSequence(self.train_config.seed).generate_state(3)]

    def init(self, hyperparams) -> HostState:
        """Fresh parameters, empty replay, reset envs and the held-out states."""
        c = self.train_config
        train_seed, _, heldout_seed = self._seeds()
        self._open_envs()
        obs, info = self.envs.reset(seed=train_seed)
        key = seeding.seed_keys(c.seed, 1)[0]
        key, agent_key = jax.random.split(key)
        agent_state = self.agent.init(agent_key, obs[0], hyperparams)
        buffer = self.replay.init(jnp.asarray(obs[0]), self.agent_config.buffer_size,
                                  c.num_envs)
        lives = np.asarray(info["lives"]) if "lives" in info else None
        book = skeleton.new_bookkeeping(agent_state.params,
                                        jnp.asarray(self._collect_heldout(heldout_seed)))
        return HostState(
            agent=agent_state, buffer=buffer, key=key, step=0, obs=obs,
            first=np.ones(c.num_envs, bool), pending_reset=np.zeros(c.num_envs, bool),
            lives=lives, episode_return=np.zeros(c.num_envs, np.float64),
            book=_host_counts(book, 0),
            replay_writes=np.zeros(self.replay.num_rings(c.num_envs), np.int64))

    def _open_envs(self) -> None:
        """Build the training and evaluation vector envs (once)."""
        c = self.train_config
        if self.envs is None:
            self.envs = (self._train_envs if self._train_envs is not None else
                         gymnasium_vector.make_vector(self.factory, c.num_envs))
        if self.eval_envs is None:
            self.eval_envs = gymnasium_vector.make_vector(self.factory, c.num_eval_episodes)
        self.autoreset_mode = gymnasium_vector.autoreset_mode(self.envs)
        if self.autoreset_mode == gymnasium_vector.AutoresetMode.NEXT_STEP and \
                self.agent_config.n_step > 1 and \
                isinstance(self.replay, UniformReplay):
            raise ConfigError("n_step", self.agent_config.n_step,
                              "must be 1 with a next-step-autoreset vector env (its reset "
                              "steps break the n-step layout); use same-step autoreset")

    def random_actions(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n actions drawn uniformly from the action space with a NumPy generator."""
        space = self.action_space
        if isinstance(space, gym.spaces.Discrete):
            return rng.integers(0, space.n, n)
        return rng.uniform(space.low, space.high, (n,) + space.shape).astype(space.dtype)

    def greedy_actions(self, params, obs, key, hyperparams=None) -> np.ndarray:
        """The agent's greedy actions for a batch of observations, as the env takes them."""
        hyperparams = self.hyperparams if hyperparams is None else hyperparams
        actions, _ = self._greedy(params, jnp.asarray(obs), key, hyperparams)
        return np.asarray(actions)

    def _collect_heldout(self, seed):
        """Observations visited by a uniformly random policy (Mnih et al. 2013)."""
        rng = np.random.default_rng(seed)
        envs, n = self.eval_envs, self.train_config.num_heldout_states
        obs, _ = envs.reset(seed=seed)
        visited = []
        while sum(len(o) for o in visited) < n:
            visited.append(obs)
            obs, *_ = envs.step(self.random_actions(rng, envs.num_envs))
        return np.concatenate(visited)[:n]

    def _vector_step(self, state: HostState, hyperparams) -> dict:
        """One step of every env with the exploration policy; returns the window row."""
        key, actions, probs = self._act(state.agent, hyperparams, state.key, state.obs,
                                        state.step)
        actions = np.asarray(actions)
        next_obs, reward, terminated, truncated, info = self.envs.step(actions)
        reward = np.asarray(reward, np.float64)
        if self.autoreset_mode == gymnasium_vector.AutoresetMode.NEXT_STEP:
            valid = ~state.pending_reset
            done = (terminated | truncated) & valid
            final_obs = next_obs
            next_first = ~valid
            pending = done
        else:
            valid = np.ones(len(actions), bool)
            done = terminated | truncated
            final_obs = next_obs.copy()
            if done.any():
                mask = info["_final_obs"]
                final_obs[mask] = np.stack(info["final_obs"][mask])
            next_first = done
            pending = state.pending_reset
        terminal = terminated & valid
        lives = np.asarray(info["lives"]) if "lives" in info else None
        if self.train_config.terminal_on_life_loss and lives is not None and \
                state.lives is not None:
            terminal = terminal | ((lives < state.lives) & valid)
        learn_reward = np.clip(reward, -1.0, 1.0) if self.clip_rewards else reward
        row = {"obs": state.obs, "action": actions.astype(self.action_dtype),
               "reward": learn_reward.astype(np.float32), "terminated": terminal,
               "next_obs": final_obs, "action_prob": np.asarray(probs, np.float32),
               "last": done | terminal, "valid": valid, "first": state.first,
               "episode_end": done}
        episode_return = state.episode_return + np.where(valid, reward, 0.0)
        state.book = skeleton.count_episodes(state.book, float(np.sum(episode_return[done])),
                                             int(np.sum(done)))
        state.episode_return = np.where(done | ~valid, 0.0, episode_return)
        state.key, state.obs, state.first, state.pending_reset = key, next_obs, next_first, pending
        state.lives = lives
        state.step += self.train_config.num_envs
        return row

    def collect_window(self, state: HostState, hyperparams, num_steps: int) -> dict:
        """Step every env ``num_steps`` times with the exploration policy.

        Updates ``state`` (observations, key, step count, finished episodes in its
        bookkeeping) and returns the window: a dict of arrays [num_steps, num_envs, ...]
        (obs, action, reward, terminated, next_obs — the pre-reset observation —,
        action_prob, last, valid, first, episode_end), the layout the replay adapters of
        ``qlearn.loops.host_replay`` add.
        """
        rows = [self._vector_step(state, hyperparams) for _ in range(num_steps)]
        return {name: np.stack([row[name] for row in rows]) for name in rows[0]}

    def _iteration(self, state: HostState, hyperparams) -> None:
        window = self.collect_window(state, hyperparams, self.sizes.collect_steps)
        state.replay_writes = state.replay_writes + self.replay.slot_writes(window)
        step_before = state.step - self.sizes.iteration_steps
        learn = state.step >= self.agent_config.learning_starts
        state.agent, state.buffer, state.key, sums = self._learn(
            state.agent, state.buffer, window, hyperparams, state.key, learn,
            skeleton.crossed(step_before, state.step, self.agent_config.target_update_period),
            state.step)
        if learn:
            state.book = skeleton.count_losses(state.book, sums,
                                               self.sizes.updates_per_iteration)

    def greedy_returns(self, params, seed: int, hyperparams=None) -> np.ndarray:
        """Raw undiscounted returns of ``num_eval_episodes`` greedy episodes (epsilon-greedy
        with ``eval_epsilon``), one per eval env, each to its end or ``eval_step_limit``
        steps; ``seed`` seeds the envs, the epsilon draws and the agent's greedy key (the
        CEM of QT-Opt). Returns [episodes]."""
        envs = self.eval_envs
        if envs is None:
            envs = self.eval_envs = gymnasium_vector.make_vector(
                self.factory, self.train_config.num_eval_episodes)
        obs, _ = envs.reset(seed=seed)
        returns = np.zeros(envs.num_envs)
        done = np.zeros(envs.num_envs, bool)
        rng = np.random.default_rng(seed)
        key = seeding.seed_keys(seed, 2)[0]
        epsilon = self.train_config.eval_epsilon
        for _ in range(self.eval_step_limit):
            key, greedy_key = jax.random.split(key)
            actions = self.greedy_actions(params, obs, greedy_key, hyperparams)
            if epsilon > 0:
                explore = rng.random(envs.num_envs) < epsilon
                explore = explore.reshape((-1,) + (1,) * (actions.ndim - 1))
                actions = np.where(explore, self.random_actions(rng, envs.num_envs), actions)
            obs, reward, terminated, truncated, _ = envs.step(actions)
            returns += np.where(done, 0.0, reward)
            done |= terminated | truncated
            if done.all():
                break
        return returns

    def chunk(self, state: HostState, hyperparams, plan):
        """Run one chunk of ``chunk_plans`` (its iterations, then an evaluation if due).

        Returns (state, metrics) with the JAX-native loop's metric names, each as an
        array of shape [1] (one seed).
        """
        start, num_iterations, evaluate = plan
        if state.restored:
            self.resume_envs(state)
        if state.step != start:
            raise ValueError(f"the chunk starts at step {start}, the state is at {state.step}")
        before = skeleton.update_totals(state.book)
        for _ in range(num_iterations):
            self._iteration(state, hyperparams)
        epsilon = self.agent.exploration_parameter(hyperparams, jnp.int32(state.step))
        return state, self.close_chunk(state, hyperparams, evaluate, epsilon, before)

    def close_chunk(self, state, hyperparams, evaluate: bool, epsilon, before) -> dict:
        """The end of a chunk: an evaluation if due, then the chunk's metrics.

        ``state``: any state with ``agent``, ``step`` and ``book`` (a HostState, or
        ``qlearn.distributed.apex``'s); ``before``: ``skeleton.update_totals`` at the
        chunk's start. An evaluation runs the greedy episodes, values the held-out states
        and closes the skeleton's bookkeeping. Returns the JAX-native loop's metric
        names, each as an array of shape [1] (one seed).
        """
        book, params = state.book, state.agent.params
        finite = skeleton.all_finite(jnp.asarray(book.loss_sum, jnp.float32), params)
        training = skeleton.training_metrics(before, book)
        if evaluate:
            eval_seed = self._seeds()[1] + book.evaluations * self.train_config.num_eval_episodes
            returns = jnp.asarray(self.greedy_returns(params, eval_seed, hyperparams),
                                  jnp.float32)
            # max-Q of the held-out states (QT-Opt: Q_1 at the CEM argmax, keyed by the
            # evaluation's seed so the run's own key stream is left alone)
            heldout_key = seeding.seed_keys(eval_seed, 2)[1]
            _, heldout_q = self._greedy(params, book.heldout_obs, heldout_key, hyperparams)
            book, metrics = skeleton.close_evaluation(book, params, returns, heldout_q)
            state.book = _host_counts(book, int(book.evaluations))
        else:
            metrics = skeleton.skipped_metrics()
        metrics.update(training, step=jnp.int32(state.step), evaluated=jnp.bool_(evaluate),
                       finite=finite, epsilon=jnp.float32(epsilon),
                       learning_rate=self.agent.learning_rate(state.agent, hyperparams))
        return {k: np.asarray(jax.device_get(v))[None] for k, v in metrics.items()}

    # ----- the skeleton's Trainer interface ---------------------------------------------
    def init_state(self, hyperparams) -> HostState:
        return self.init(hyperparams)

    def run_chunk(self, state, hyperparams, plan):
        return self.chunk(state, hyperparams, plan)

    def view(self, state) -> interfaces.View:
        """The state with a leading seed axis of 1 (any state with agent, book and step:
        also ``apex``'s)."""
        add_axis = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], tree)
        return interfaces.View(agent=add_axis(state.agent), book=add_axis(state.book),
                             step=jnp.asarray([state.step], jnp.int32))

    def params_template(self):
        example = jnp.zeros(self.observation_shape, self.observation_dtype)
        return jax.eval_shape(
            jax.vmap(lambda key: self.agent.init(key, example, self.hyperparams).params),
            seeding.seed_keys(0, 1))

    def evaluate_params(self, params, seed: int) -> np.ndarray:
        one = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[0], params)
        return self.greedy_returns(one, seed)[None]

    def close(self) -> None:
        for envs in (self.envs, self.eval_envs):
            if envs is not None:
                envs.close()


def make_trainer(agent_config, train_config, env=None, train_envs=None,
                 replay: str = "auto", clip_rewards: bool | None = None) -> HostTrainer:
    """Validate both configs and build the host run (arguments as ``HostTrainer``)."""
    validate(agent_config, train_config, env)
    return HostTrainer(agent_config, train_config, env, train_envs, replay, clip_rewards)
