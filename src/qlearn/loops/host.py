"""DQN on any Gymnasium environment with discrete actions, and QT-Opt on any with a
box action space, stepped on the host.

The environments (``gymnasium.vector`` envs, or Atari with DQN's preprocessing) run in
Python; everything else is compiled: batched acting is one jitted call per vector step,
and at the end of each collection window one jitted call adds the window to replay, runs
its gradient steps (a ``lax.scan`` beyond ``MAX_UNROLLED_UPDATES`` of them, else traced in
sequence, see ``_learn_impl``) and updates the target network when due. Same agents
(``qlearn.agents.dqn``, ``qlearn.agents.qt_opt``, through the agent interface of
``qlearn.loops.jax_native.Trainer``), same chunk plan, metrics and best-parameter
bookkeeping (``qlearn.loops.common``) as the JAX-native loop, and the same callback
contract for the API's run folder.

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

import dataclasses
from typing import Any, Callable

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from qlearn.agents import dqn, qt_opt
from qlearn.agents.registry import hyperparams
from qlearn.core import seeding
from qlearn.envs import atari, gymnasium_vector
from qlearn.errors import ConfigError
from qlearn.loops import common, jax_native
from qlearn.networks.catalog import check_observation
from qlearn.replay import uniform

# Gradient steps per window up to which they are traced in sequence rather than scanned.
MAX_UNROLLED_UPDATES = 8
# Steps after which a greedy evaluation episode is cut when the env has no time limit.
DEFAULT_EVAL_STEP_LIMIT = 100_000
_TRANSITION_FIELDS = {f.name for f in dataclasses.fields(uniform.Transition)}


def build_agent(agent_config, space: gym.Space, label):
    """The agent of a config for a Gymnasium action space; a one-line ConfigError when
    the kinds do not match (DQN needs ``Discrete`` actions, QT-Opt a bounded 1-D ``Box``)."""
    if isinstance(agent_config, qt_opt.QTOptConfig):
        if not isinstance(space, gym.spaces.Box):
            raise ConfigError("env", label, f"has action space {type(space).__name__}; "
                              f"QT-Opt needs continuous (box) actions")
        if len(space.shape) != 1 or not (np.all(np.isfinite(space.low))
                                         and np.all(np.isfinite(space.high))):
            raise ConfigError("env", label, f"has a box action space of shape "
                              f"{tuple(space.shape)} with bounds [{space.low}, {space.high}]; "
                              f"QT-Opt needs a 1-D box with finite bounds")
        return qt_opt.QTOpt(agent_config, space.low, space.high)
    if not isinstance(space, gym.spaces.Discrete):
        raise ConfigError("env", label, f"has action space {type(space).__name__}; "
                          f"DQN needs discrete actions")
    return dqn.DQN(agent_config, int(space.n))


def validate(agent, run: jax_native.TrainConfig, env=None) -> None:
    """Check both configs for the host loop; raises ConfigError (one line)."""
    jax_native.validate(agent, run, host=True)
    if run.offline:
        raise ConfigError("offline", run.offline, "is supported on the jax_native loop only")
    if run.num_seeds != 1:
        raise ConfigError("num_seeds", run.num_seeds, "must be 1 with the host loop")
    if run.diagnose_overestimation:
        raise ConfigError("diagnose_overestimation", True,
                          "is supported on the jax_native loop only")
    factory = gymnasium_vector.env_factory(run.env if env is None else env,
                                           run.repeat_action_probability)
    probe = factory()
    try:
        build_agent(agent, probe.action_space, run.env)
        network = getattr(agent, "network", None)  # QT-Opt: MLP critics on flat obs
        problem = network and check_observation(network, probe.observation_space.shape)
        if problem:
            raise ConfigError("network", network, f"{problem} (env {run.env})")
    finally:
        probe.close()


def _transition(**fields) -> uniform.Transition:
    """A Transition from the fields this version of it has."""
    return uniform.Transition(**{k: v for k, v in fields.items() if k in _TRANSITION_FIELDS})


class UniformReplay:
    """``qlearn.replay.uniform`` fed a window of [steps, num_envs] rows, some invalid.

    Replayed through the agent's window sampler (n-step), which finds an env's next step
    ``num_envs`` slots on: true while every row is valid (same-step autoreset).
    """

    def __init__(self, agent, num_envs: int):
        self.agent, self.num_envs = agent, num_envs

    def init(self, example_obs, capacity: int, num_envs: int):
        example = _transition(obs=example_obs, action=self.agent.example_action(),
                              reward=jnp.float32(0),
                              discount=jnp.float32(0), next_obs=example_obs,
                              action_prob=jnp.float32(0), last=jnp.bool_(False))
        return uniform.init(example, capacity)

    def add_window(self, buffer, window, gamma):
        def add_step(buffer, row):
            transitions = _transition(
                obs=row["obs"], action=row["action"], reward=row["reward"],
                discount=gamma * (1.0 - row["terminated"].astype(jnp.float32)),
                next_obs=row["next_obs"], action_prob=row["action_prob"], last=row["last"])
            return add_masked(buffer, transitions, row["valid"]), None

        return jax.lax.scan(add_step, buffer, window)[0]

    def sample(self, buffer, key):
        return self.agent.sample(buffer, key, self.num_envs)


class FrameReplay:
    """``qlearn.replay.frames`` (each frame stored once, stacks rebuilt when sampled) fed
    the same windows; for observations [stack, height, width] uint8 (Atari)."""

    def __init__(self, stack_size: int, batch_size: int, n_step: int):
        self.stack_size, self.batch_size, self.n_step = stack_size, batch_size, n_step

    def init(self, example_obs, capacity: int, num_envs: int):
        from qlearn.replay import frames

        return frames.init(example_obs.shape[1:], capacity, num_envs)

    def add_window(self, buffer, window, gamma):
        from qlearn.replay import frames

        def add_step(buffer, row):
            discount = gamma * (1.0 - row["terminated"].astype(jnp.float32))
            return frames.add(buffer, row["obs"][:, -1], row["first"], row["action"],
                              row["reward"], discount, row["action_prob"], row["last"],
                              row["episode_end"], row["next_obs"][:, -1], row["valid"]), None

        return jax.lax.scan(add_step, buffer, window)[0]

    def sample(self, buffer, key):
        from qlearn.replay import frames

        batch = frames.sample(buffer, key, self.batch_size, self.stack_size, self.n_step)
        # Without the barrier XLA fuses the frame gather into the first convolution and
        # runs it about 2x slower.
        transitions, continues = jax.lax.optimization_barrier(batch)
        return uniform.Window(_transition(**transitions), continues)


def add_masked(buffer: uniform.ReplayBuffer, batch, valid) -> uniform.ReplayBuffer:
    """Add the rows of ``batch`` (leading dim n) where ``valid`` [n] holds, in order."""
    capacity = buffer.capacity
    count = jnp.sum(valid.astype(jnp.int32))
    offset = jnp.cumsum(valid.astype(jnp.int32)) - 1
    index = jnp.where(valid, (buffer.position + offset) % capacity, capacity)
    storage = jax.tree_util.tree_map(lambda s, x: s.at[index].set(x, mode="drop"),
                                     buffer.storage, batch)
    return uniform.ReplayBuffer(storage, ((buffer.position + count) % capacity).astype(jnp.int32),
                                jnp.minimum(buffer.size + count, capacity).astype(jnp.int32))


@struct.dataclass
class HostView:
    """What the API's callback sees of a host run, with a leading seed axis of 1 like the
    JAX-native runner: parameters, optimiser state, best parameters, the step count."""

    agent: Any  # the agent's state (dqn.DQNState, qt_opt.QTOptState)
    best_params: Any
    best_eval_return: jax.Array
    step: jax.Array


@dataclasses.dataclass
class HostState:
    """A host run between iterations: device arrays (learner, replay, key) and host ones."""

    agent: Any
    buffer: Any
    key: jax.Array
    step: int
    obs: np.ndarray  # [num_envs, *obs_shape]
    first: np.ndarray  # [num_envs] bool: obs is the first of its episode
    pending_reset: np.ndarray  # [num_envs] bool: NEXT_STEP mode, the next step resets
    lives: np.ndarray | None
    episode_return: np.ndarray  # [num_envs] raw score of the running episodes
    heldout_obs: jax.Array
    best_params: Any
    best_eval_return: jax.Array
    finished_return_sum: float = 0.0
    finished_count: int = 0
    loss_sum: Any = 0.0
    loss_count: int = 0
    evaluations: int = 0


class HostTrainer:
    """A DQN or QT-Opt run on Gymnasium envs; see the module docstring.

    Args:
      agent_config, train_config: validated configs (``validate``).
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

    def __init__(self, agent_config, train_config: jax_native.TrainConfig,
                 env=None, train_envs=None, replay: str = "auto",
                 clip_rewards: bool | None = None):
        self.agent_config, self.train_config = agent_config, train_config
        source = self.source = train_config.env if env is None else env
        self.factory = gymnasium_vector.env_factory(source,
                                                    train_config.repeat_action_probability)
        self.is_atari = atari.is_atari(source)
        self.clip_rewards = self.is_atari if clip_rewards is None else clip_rewards
        self._train_envs = train_envs
        probe = self.factory()
        self.observation_shape = tuple(probe.observation_space.shape)
        self.observation_dtype = probe.observation_space.dtype
        self.action_space = probe.action_space
        self.agent = build_agent(agent_config, probe.action_space, train_config.env)
        self.action_dtype = np.asarray(self.agent.example_action()).dtype  # as replay stores
        limit = getattr(probe.spec, "max_episode_steps", None) if probe.spec else None
        probe.close()
        if self.is_atari:
            limit = atari.MAX_EPISODE_FRAMES // atari.FRAME_SKIP
        self.eval_step_limit = limit or DEFAULT_EVAL_STEP_LIMIT
        self.hp = hyperparams(agent_config)
        num_envs = train_config.num_envs
        self.collect_steps = max(1, agent_config.train_period // num_envs)
        self.iteration_steps = num_envs * self.collect_steps
        self.updates_per_iteration = agent_config.num_gradient_steps * max(
            1, self.iteration_steps // agent_config.train_period)
        self.replay = self._make_replay(replay)
        self._act = jax.jit(self._act_impl)
        self._greedy = jax.jit(self.agent.greedy)
        self._learn = jax.jit(self._learn_impl, donate_argnums=1, static_argnums=(5, 6))
        self.envs = None
        self.eval_envs = None

    def _make_replay(self, replay: str):
        c = self.agent_config
        if replay == "frames" or (replay == "auto" and self.is_atari):
            if not isinstance(self.agent, dqn.DQN):
                raise ConfigError("replay", replay, "frame replay stores discrete actions "
                                  "(DQN); use \"uniform\"")
            return FrameReplay(self.observation_shape[0], c.batch_size, c.n_step)
        return UniformReplay(self.agent, self.train_config.num_envs)

    def chunk_plans(self, step: int) -> list[tuple[int, int, bool]]:
        """The chunks of the run from ``step`` on (``qlearn.loops.common.chunk_plans``)."""
        return common.chunk_plans(self.train_config, self.iteration_steps, step)

    # ----- compiled pieces ---------------------------------------------------------------
    def _act_impl(self, agent_state, hp, key, obs, step):
        key, act_key = jax.random.split(key)
        actions, probs = self.agent.act(agent_state, hp, act_key, obs, step)
        return key, actions, probs

    def _learn_impl(self, agent_state, buffer, window, hp, key, learn: bool,
                    update_target: bool):
        """Add a window, run its gradient steps (``learn``), update the target if due.

        ``learn`` and ``update_target`` are decided on the host from the step count, so
        they are static (at most four programs): a ``lax.cond`` around the gradient steps
        would make XLA copy the whole replay buffer into the conditional at every call.
        """
        buffer = self.replay.add_window(buffer, window, hp["gamma"])
        key, learn_key = jax.random.split(key)
        loss_sum = jnp.zeros((), jnp.float32)
        if learn:
            def one(carry, step_key):
                agent_state, loss_sum = carry
                batch = self.replay.sample(buffer, step_key)
                agent_state, loss = self.agent.update(agent_state, hp, batch)
                return (agent_state, loss_sum + loss), None

            keys = jax.random.split(learn_key, self.updates_per_iteration)
            if self.updates_per_iteration <= MAX_UNROLLED_UPDATES:
                # Traced one after another into the same program: XLA on CPU copies the
                # whole replay buffer into any loop that reads it (measured 0.3 s per
                # call for a 50k-frame buffer, 6x the Nature CNN update), even a
                # fully unrolled scan.
                carry = (agent_state, loss_sum)
                for step_key in keys:
                    carry, _ = one(carry, step_key)
                agent_state, loss_sum = carry
            else:
                (agent_state, loss_sum), _ = jax.lax.scan(one, (agent_state, loss_sum), keys)
        if update_target:
            agent_state = self.agent.update_target(agent_state, hp)
        return agent_state, buffer, key, loss_sum

    # ----- the run -----------------------------------------------------------------------
    def _seeds(self):
        """(train env seed, eval env seed, held-out rng seed), all from the run's seed."""
        return [int(s) for s in np.random.SeedSequence(self.train_config.seed).generate_state(3)]

    def init(self, hp) -> HostState:
        """Fresh parameters, empty replay, reset envs and the held-out states."""
        c = self.train_config
        train_seed, _, heldout_seed = self._seeds()
        if self.envs is None:
            self.envs = (self._train_envs if self._train_envs is not None else
                         gymnasium_vector.make_vector(self.factory, c.num_envs))
        if self.eval_envs is None:
            self.eval_envs = gymnasium_vector.make_vector(self.factory, c.num_eval_episodes)
        self.autoreset_mode = gymnasium_vector.autoreset_mode(self.envs)
        if self.autoreset_mode == gymnasium_vector.AutoresetMode.NEXT_STEP and \
                getattr(self.agent_config, "n_step", 1) > 1 and \
                isinstance(self.replay, UniformReplay):
            raise ConfigError("n_step", self.agent_config.n_step,
                              "must be 1 with a next-step-autoreset vector env (its reset "
                              "steps break the n-step layout); use same-step autoreset")
        obs, info = self.envs.reset(seed=train_seed)
        key = seeding.seed_keys(c.seed, 1)[0]
        key, agent_key = jax.random.split(key)
        agent_state = self.agent.init(agent_key, obs[0], hp)
        buffer = self.replay.init(jnp.asarray(obs[0]), self.agent_config.buffer_size,
                                  c.num_envs)
        lives = np.asarray(info["lives"]) if "lives" in info else None
        return HostState(
            agent=agent_state, buffer=buffer, key=key, step=0, obs=obs,
            first=np.ones(c.num_envs, bool), pending_reset=np.zeros(c.num_envs, bool),
            lives=lives, episode_return=np.zeros(c.num_envs, np.float64),
            heldout_obs=jnp.asarray(self._collect_heldout(heldout_seed)),
            best_params=agent_state.params, best_eval_return=jnp.float32(-jnp.inf))

    def random_actions(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n actions drawn uniformly from the action space with a NumPy generator."""
        space = self.action_space
        if isinstance(space, gym.spaces.Discrete):
            return rng.integers(0, space.n, n)
        return rng.uniform(space.low, space.high, (n,) + space.shape).astype(space.dtype)

    def greedy_actions(self, params, obs, key, hp=None) -> np.ndarray:
        """The agent's greedy actions for a batch of observations, as the env takes them."""
        actions, _ = self._greedy(params, jnp.asarray(obs), key, self.hp if hp is None else hp)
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

    def _vector_step(self, state: HostState, hp) -> dict:
        """One step of every env with the exploration policy; returns the window row."""
        key, actions, probs = self._act(state.agent, hp, state.key, state.obs, state.step)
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
        state.finished_return_sum += float(np.sum(episode_return[done]))
        state.finished_count += int(np.sum(done))
        state.episode_return = np.where(done | ~valid, 0.0, episode_return)
        state.key, state.obs, state.first, state.pending_reset = key, next_obs, next_first, pending
        state.lives = lives
        state.step += self.train_config.num_envs
        return row

    def _iteration(self, state: HostState, hp) -> None:
        rows = [self._vector_step(state, hp) for _ in range(self.collect_steps)]
        window = {name: np.stack([row[name] for row in rows]) for name in rows[0]}
        step_before, period = state.step - self.iteration_steps, self.agent_config.target_update_period
        learn = state.step >= self.agent_config.learning_starts
        state.agent, state.buffer, state.key, loss_sum = self._learn(
            state.agent, state.buffer, window, hp, state.key, learn,
            state.step // period > step_before // period)
        if learn:
            state.loss_sum = state.loss_sum + loss_sum
            state.loss_count += self.updates_per_iteration

    def greedy_returns(self, params, seed: int, hp=None) -> np.ndarray:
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
            actions = self.greedy_actions(params, obs, greedy_key, hp)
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

    def chunk(self, state: HostState, hp, plan):
        """Run one chunk of ``chunk_plans`` (its iterations, then an evaluation if due).

        Returns (state, metrics) with the JAX-native loop's metric names, each as an
        array of shape [1] (one seed).
        """
        start, num_iterations, evaluate = plan
        assert state.step == start, (state.step, start)
        for _ in range(num_iterations):
            self._iteration(state, hp)
        epsilon = self.agent.exploration_parameter(hp, jnp.int32(state.step))
        return state, self.chunk_metrics(state, hp, evaluate, epsilon)

    def chunk_metrics(self, state, hp, evaluate: bool, epsilon) -> dict:
        """The end of a chunk: an evaluation if due, then the chunk's metrics.

        ``state``: a HostState, or any state with its bookkeeping fields (agent, step,
        heldout_obs, best_params, best_eval_return, the finished-episode and loss
        accumulators, evaluations; ``qlearn.distributed.apex`` passes its own). An
        evaluation runs the greedy episodes, values the held-out states, keeps the best
        parameters and resets the accumulators. Returns the JAX-native loop's metric
        names, each as an array of shape [1] (one seed).
        """
        loss_sum = jnp.asarray(state.loss_sum, jnp.float32)
        finite = common.all_finite(loss_sum, state.agent.params)
        if evaluate:
            eval_seed = self._seeds()[1] + state.evaluations * self.train_config.num_eval_episodes
            returns = jnp.asarray(self.greedy_returns(state.agent.params, eval_seed, hp),
                                  jnp.float32)
            state.evaluations += 1
            # max-Q of the held-out states (QT-Opt: Q_1 at the CEM argmax, keyed by the
            # evaluation's seed so the run's own key stream is left alone)
            heldout_key = seeding.seed_keys(eval_seed, 2)[1]
            _, heldout_q = self._greedy(state.agent.params, state.heldout_obs, heldout_key, hp)
            metrics = common.evaluation_metrics(
                returns, heldout_q,
                jnp.float32(state.finished_return_sum), jnp.float32(state.finished_count),
                loss_sum, jnp.float32(state.loss_count))
            state.best_params, state.best_eval_return = common.keep_best(
                state.agent.params, state.best_params, state.best_eval_return, returns)
            state.finished_return_sum, state.finished_count = 0.0, 0
            state.loss_sum, state.loss_count = 0.0, 0
        else:
            metrics = common.skipped_metrics()
        metrics.update(step=jnp.int32(state.step), evaluated=jnp.bool_(evaluate),
                       finite=finite, epsilon=jnp.float32(epsilon))
        return {k: np.asarray(jax.device_get(v))[None] for k, v in metrics.items()}

    def view(self, state: HostState) -> HostView:
        """The state as the API's callback sees it (leading seed axis of 1); any state with
        agent, best_params, best_eval_return and step (also ``apex``'s)."""
        add_axis = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], tree)
        return HostView(agent=add_axis(state.agent), best_params=add_axis(state.best_params),
                        best_eval_return=add_axis(state.best_eval_return),
                        step=jnp.asarray([state.step], jnp.int32))

    def params_template(self):
        """Shapes of the stacked ([1, ...]) parameters of this run."""
        hp = self.hp
        example = jnp.zeros(self.observation_shape, self.observation_dtype)
        return jax.eval_shape(
            jax.vmap(lambda key: self.agent.init(key, example, hp).params),
            seeding.seed_keys(0, 1))

    def evaluate_seeds(self, params, seed: int) -> np.ndarray:
        """Greedy returns of stacked parameters [1, ...]; returns [1, num_eval_episodes]."""
        one = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[0], params)
        return self.greedy_returns(one, seed)[None]

    def close(self) -> None:
        for envs in (self.envs, self.eval_envs):
            if envs is not None:
                envs.close()


def make_train(agent_config, train_config, env=None, train_envs=None,
               replay: str = "auto", clip_rewards: bool | None = None) -> HostTrainer:
    """Validate both configs and build the host run (arguments as ``HostTrainer``)."""
    validate(agent_config, train_config, env)
    return HostTrainer(agent_config, train_config, env, train_envs, replay, clip_rewards)


def run(trainer: HostTrainer, on_chunk: Callable[[HostView, dict], None] | None = None,
        hp=None, runner=None):
    """Train chunk by chunk; ``on_chunk(view, metrics)`` after every chunk, as the
    JAX-native ``run``. Returns (final HostView, list of chunk metrics)."""
    if runner is not None:
        raise ValueError("the host loop cannot continue from a saved runner")
    hp = trainer.hp if hp is None else hp
    state = trainer.init(hp)
    history = []
    for plan in trainer.chunk_plans(0):
        state, metrics = trainer.chunk(state, hp, plan)
        history.append(metrics)
        if on_chunk is not None:
            on_chunk(trainer.view(state), metrics)
    trainer.final_state = state
    return trainer.view(state), history
