"""Tabular TD control from experience: Q-learning, SARSA, expected SARSA.

One update for all three (Sutton & Barto 2018, ch. 6), with the TD targets of
``qlearn.core.targets`` (the same functions DQN uses):

    Q(s, a) <- Q(s, a) + alpha * td_error(Q[s], a, y)
    y = r + discount * max_a' Q(s', a')                   q_learning  (Watkins 1989)
    y = r + discount * Q(s', a'),  a' ~ pi(.|s')          sarsa       (Rummery & Niranjan 1994)
    y = r + discount * sum_a' pi(a'|s') Q(s', a')         expected_sarsa (van Seijen et al. 2009)

``discount`` is 0 at a true termination and gamma otherwise; a time-limit truncation
bootstraps from the pre-reset next state. pi is the exploration policy of
``qlearn.core.exploration`` (epsilon-greedy, its mixture form, or Boltzmann) with a
schedule over env steps; the step size is constant (alpha) or 1 / N(s, a)^omega, with
N(s, a) the visits of (s, a) including this one (omega = 1: the sample average).

The whole run of one seed is a ``lax.scan`` over evaluation chunks; ``jax.vmap`` over
seeds trains many at once. Only shapes and counts are static: the floats (alpha, gamma,
epsilon, temperature, omega, initial Q) are a traced ``hyperparams`` dict, so a sweep over
them is a vmap too. Runs are counted in env steps (``total_steps``) or in episodes
(``num_episodes``); every count is per seed.

After every chunk the greedy policy of Q is evaluated EXACTLY on the model (the expected
undiscounted return within the time limit, from the start distribution), so learning
curves carry no evaluation noise.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from qlearn.core.hyperparams import traced_floats
from qlearn.core import exploration, schedules, seeding, targets
from qlearn.envs.toy_text import TabularEnv, TabularEnvParams, sample_index
from qlearn.tabular.td_config import ALGOS, STEP_SIZES, TDConfig, TDRunConfig, default_num_evals

BLOCK_STEPS = 64  # env steps whose uniforms are drawn together (one PRNG call)


def traced_hyperparams(config: TDConfig) -> dict[str, jax.Array]:
    """The traced float hyperparameters of ``config`` as float32 scalars."""
    return traced_floats(config)


def validate(config: TDConfig, run: TDRunConfig | None = None) -> None:
    """Check both configs before anything is compiled; raises ConfigError (one line)."""
    config.validate()
    if run is not None:
        run.validate()


# ----------------------------------------------------------------------------------------
# The update, for one transition.


def td_target(algo: str, r_t, discount_t, q_t, a_t=None, probs_t=None):
    """The TD target y for ``algo`` from ``qlearn.core.targets`` (static ``algo``).

    Args:
      algo: "q_learning", "sarsa" or "expected_sarsa".
      r_t: scalar reward.
      discount_t: scalar discount (0 at a true termination).
      q_t: [A] table row of the (pre-reset) next state.
      a_t: next action (sarsa).
      probs_t: [A] next-action probabilities (expected_sarsa).
    Returns:
      scalar target.
    """
    if algo == "q_learning":
        return targets.q_learning_target(r_t, discount_t, q_t)
    if algo == "sarsa":
        return targets.sarsa_target(r_t, discount_t, q_t, a_t)
    if algo == "expected_sarsa":
        return targets.expected_sarsa_target(r_t, discount_t, q_t, probs_t)
    raise ValueError(f"algo: {algo!r} is not one of {ALGOS}")


def update_table(q, s_tm1, a_tm1, target, alpha):
    """Q[s, a] += alpha * td_error(Q[s], a, y). q: [S, A]; returns (new q, TD error)."""
    delta = targets.td_error(q[s_tm1], a_tm1, target)
    return q.at[s_tm1, a_tm1].add(alpha * delta), delta


def _draw(probs, u):
    """Inverse-CDF draw of an action from probs [A] with a uniform u (one uniform per
    draw instead of one PRNG split per draw, as ``core.exploration.sample_action``)."""
    return sample_index(jnp.cumsum(probs), u)


def greedy_return(q, params: TabularEnvParams):
    """Exact expected undiscounted return of the greedy policy of q within the time limit.

    E[sum_{t < T} r_t] from the start distribution, by T = max_steps_in_episode sweeps of
    V <- r_pi + C_pi V from V = 0 (finite-horizon policy evaluation on the model).

    Args:
      q: [S, A] table.
      params: the env's model arrays.
    Returns:
      scalar float32.
    """
    policy = jnp.argmax(q, axis=-1)
    states = jnp.arange(q.shape[0])
    next_state = params.next_state[states, policy]  # [S, K]
    prob = params.prob[states, policy]
    reward = jnp.sum(prob * params.reward[states, policy], axis=-1)
    cont = prob * (1.0 - params.terminated[states, policy].astype(jnp.float32))
    v = jax.lax.fori_loop(0, params.max_steps_in_episode,
                          lambda _, v: reward + jnp.sum(cont * v[next_state], axis=-1),
                          jnp.zeros(q.shape[0], jnp.float32))
    return jnp.dot(params.start_prob, v)


# ----------------------------------------------------------------------------------------
# The learner.


@struct.dataclass
class TDState:
    """Everything one seed carries from step to step.

    q [S, A] and counts [S, A] (N(s, a), int32); env_state; the pending next action of
    SARSA (action, has_action); key; step (env steps so far); num_episodes and
    num_terminations (episodes ended, and those ended by a true termination);
    episode_return of the running episode; chunk accumulators; and, when counting
    episodes, episode_returns / episode_lengths [num_episodes] of every episode.
    """

    q: jax.Array
    counts: jax.Array
    env_state: Any
    action: jax.Array
    has_action: jax.Array
    key: jax.Array
    step: jax.Array
    num_episodes: jax.Array
    num_terminations: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    return_sum: jax.Array
    finished: jax.Array
    abs_td_sum: jax.Array
    chunk_steps: jax.Array
    episode_returns: jax.Array
    episode_lengths: jax.Array


class TabularTD:
    """Tabular TD control on a ``TabularEnv``; see the module docstring.

    Args:
      config: the algorithm (TDConfig).
      run: the budget (TDRunConfig).
      env: a TabularEnv (e.g. from ``registry.make(id)``).
      env_params: its params.
      q_star: optional [S, A] optimal values; then metrics carry max |Q - Q*| over the
        reachable states.
    """

    def __init__(self, config: TDConfig, run: TDRunConfig, env: TabularEnv,
                 env_params: TabularEnvParams, q_star=None):
        if not isinstance(env, TabularEnv):
            raise TypeError("tabular TD needs a qlearn.envs.toy_text.TabularEnv")
        self.config, self.run, self.env, self.env_params = config, run, env, env_params
        self.num_states, self.num_actions = env.mdp.num_states, env.mdp.num_actions
        self.chunk_size = run.budget // run.num_evals  # env steps or episodes
        self.q_star = None if q_star is None else jnp.asarray(q_star, jnp.float32)
        self.reachable = jnp.asarray(env.mdp.reachable)

    # ----- pieces ------------------------------------------------------------------
    def exploration_parameter(self, hyperparams, step):
        """epsilon (or the temperature) at ``step`` env steps."""
        c = self.config
        if c.exploration == "boltzmann":
            start, end = hyperparams["temperature_start"], hyperparams["temperature_end"]
        else:
            start, end = hyperparams["epsilon_start"], hyperparams["epsilon_end"]
        return schedules.make_schedule(c.epsilon_schedule, start, end,
                                       c.epsilon_decay_steps)(step)

    def policy(self, q_row, parameter):
        """Exploration distribution [A] of one table row (core.exploration)."""
        return exploration.policy_probs(self.config.exploration, q_row, parameter)

    def step_size(self, hyperparams, count):
        """alpha for a pair visited ``count`` times (this visit included)."""
        if self.config.step_size == "constant":
            return hyperparams["learning_rate"]
        return jnp.power(count.astype(jnp.float32), -hyperparams["step_size_exponent"])

    def init(self, key, hyperparams) -> TDState:
        """Fresh table (all ``initial_q``), reset env, zeroed counters, for one seed."""
        key, reset_key = jax.random.split(key)
        _, env_state = self.env.reset(reset_key, self.env_params)
        zero_f, zero_i = jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32)
        n = self.run.num_episodes if self.run.num_episodes is not None else 0
        return TDState(
            q=jnp.full((self.num_states, self.num_actions), hyperparams["initial_q"], jnp.float32),
            counts=jnp.zeros((self.num_states, self.num_actions), jnp.int32),
            env_state=env_state, action=zero_i, has_action=jnp.zeros((), bool), key=key,
            step=zero_i, num_episodes=zero_i, num_terminations=zero_i,
            episode_return=zero_f, episode_length=zero_i, return_sum=zero_f,
            finished=zero_i, abs_td_sum=zero_f, chunk_steps=zero_i,
            episode_returns=jnp.full((n,), jnp.nan, jnp.float32),
            episode_lengths=jnp.zeros((n,), jnp.int32))

    @property
    def uniform_names(self) -> tuple[str, ...]:
        """The uniforms one env step needs, in order (only those that are random: a
        deterministic env needs no outcome draw, a fixed start no reset draw)."""
        names = ["action"]
        if self.config.algo == "sarsa":
            names.append("next_action")
        if self.env.mdp.num_outcomes > 1:
            names.append("outcome")
        if self.env.mdp.start_prob.max() < 1.0:
            names.append("reset")
        return tuple(names)

    def _unpack(self, u) -> dict:
        named = dict(zip(self.uniform_names, u))
        return {name: named.get(name, jnp.float32(0.0))
                for name in ("action", "next_action", "outcome", "reset")}

    def env_step(self, hyperparams, st: TDState, u) -> TDState:
        """One env step with its update; u: [len(uniform_names)] uniforms in [0, 1)."""
        algo = self.config.algo
        u = self._unpack(u)
        s = st.env_state.index
        q_s = st.q[s]
        parameter = self.exploration_parameter(hyperparams, st.step)
        fresh = _draw(self.policy(q_s, parameter), u["action"])
        a = jnp.where(st.has_action, st.action, fresh) if algo == "sarsa" else fresh
        env_state, reward, terminated, truncated, s_next = self.env.transition(
            st.env_state, a, u["outcome"], u["reset"], self.env_params)
        reward = reward.astype(jnp.float32)
        discount = hyperparams["gamma"] * (1.0 - terminated.astype(jnp.float32))
        q_next = st.q[s_next]
        a_next, probs_next = None, None
        if algo != "q_learning":
            probs_next = self.policy(q_next, self.exploration_parameter(hyperparams, st.step + 1))
            if algo == "sarsa":
                a_next = _draw(probs_next, u["next_action"])
        target = td_target(algo, reward, discount, q_next, a_next, probs_next)
        counts = st.counts
        if self.config.step_size == "inverse_count":
            counts = counts.at[s, a].add(1)
        alpha = self.step_size(hyperparams, counts[s, a])
        q, delta = update_table(st.q, s, a, target, alpha)

        done = jnp.logical_or(terminated, truncated)
        episode_return = st.episode_return + reward
        episode_length = st.episode_length + 1
        episode_returns, episode_lengths = st.episode_returns, st.episode_lengths
        if self.run.num_episodes is not None:
            index = jnp.where(done, st.num_episodes, self.run.num_episodes)  # past end: dropped
            episode_returns = episode_returns.at[index].set(episode_return, mode="drop")
            episode_lengths = episode_lengths.at[index].set(episode_length, mode="drop")
        return st.replace(
            q=q, counts=counts, env_state=env_state,
            action=a_next if algo == "sarsa" else st.action,
            has_action=jnp.logical_not(done) if algo == "sarsa" else st.has_action,
            step=st.step + 1,
            num_episodes=st.num_episodes + done,
            num_terminations=st.num_terminations + terminated,
            episode_return=jnp.where(done, 0.0, episode_return),
            episode_length=jnp.where(done, 0, episode_length),
            return_sum=st.return_sum + jnp.where(done, episode_return, 0.0),
            finished=st.finished + done,
            abs_td_sum=st.abs_td_sum + jnp.abs(delta),
            chunk_steps=st.chunk_steps + 1,
            episode_returns=episode_returns, episode_lengths=episode_lengths)

    def metrics(self, hyperparams, st: TDState) -> dict:
        """Per-chunk metrics (scalars) of one seed."""
        nan = jnp.float32(jnp.nan)
        v = jnp.max(st.q, axis=-1)
        if self.q_star is None:
            q_error = nan
        else:
            err = jnp.max(jnp.abs(st.q - self.q_star), axis=-1)
            q_error = jnp.max(jnp.where(self.reachable, err, 0.0))
        return {
            "step": st.step,
            "episodes": st.num_episodes,
            "terminations": st.num_terminations,
            "eval_return_mean": greedy_return(st.q, self.env_params),
            "train_episode_return": jnp.where(st.finished > 0, st.return_sum
                                              / jnp.maximum(st.finished, 1), nan),
            "start_value": jnp.dot(self.env_params.start_prob, v),
            "mean_abs_td_error": st.abs_td_sum / jnp.maximum(st.chunk_steps, 1),
            "max_abs_q_error": q_error,
            "epsilon": self.exploration_parameter(hyperparams, st.step),
        }

    def chunk(self, st: TDState, hyperparams):
        """``chunk_size`` env steps (or episodes), then metrics. Returns (state, metrics)."""
        zero_f, zero_i = jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32)
        st = st.replace(return_sum=zero_f, finished=zero_i, abs_td_sum=zero_f,
                        chunk_steps=zero_i)
        if self.run.total_steps is not None:
            num_blocks, rest = divmod(self.chunk_size, BLOCK_STEPS)
            if rest == 0:  # keep a last block outside the loop: XLA CPU runs this form
                num_blocks, rest = num_blocks - 1, BLOCK_STEPS  # ~1.4x faster (measured)
            st = jax.lax.fori_loop(0, num_blocks,
                                   lambda _, x: self._block(hyperparams, x, BLOCK_STEPS),
                                   st)
            st = self._block(hyperparams, st, rest)
        else:
            goal = st.num_episodes + self.chunk_size

            def one_step(x):
                key, u_key = jax.random.split(x.key)
                return self.env_step(hyperparams, x.replace(key=key),
                                     jax.random.uniform(u_key, (len(self.uniform_names),)))

            st = jax.lax.while_loop(lambda x: x.num_episodes < goal, one_step, st)
        return st, self.metrics(hyperparams, st)

    def _block(self, hyperparams, st: TDState, num_steps: int) -> TDState:
        """``num_steps`` env steps whose uniforms are drawn in one call."""
        key, u_key = jax.random.split(st.key)
        u = jax.random.uniform(u_key, (num_steps, len(self.uniform_names)))
        st, _ = jax.lax.scan(lambda x, u_t: (self.env_step(hyperparams, x, u_t), None),
                             st.replace(key=key), u)
        return st

    def __call__(self, key, hyperparams=None):
        """The whole run of one seed as one scan. Returns (final state, metrics
        [num_evals])."""
        hyperparams = traced_hyperparams(self.config) if hyperparams is None else hyperparams
        st = self.init(key, hyperparams)
        return jax.lax.scan(lambda x, _: self.chunk(x, hyperparams), st, None,
                            length=self.run.num_evals)


def make_trainer(config: TDConfig, run: TDRunConfig, env: TabularEnv, env_params: TabularEnvParams,
            q_star=None) -> TabularTD:
    """Validate both configs and build the learner; ``make_trainer(...)(key)`` trains one seed
    and ``jax.jit(jax.vmap(make_trainer(...)))(seed_keys(run))`` trains every seed."""
    validate(config, run)
    return TabularTD(config, run, env, env_params, q_star)


def seed_keys(run: TDRunConfig):
    """One distinct key per seed of ``run`` (``qlearn.core.seeding.seed_keys``)."""
    return seeding.seed_keys(run.seed, run.num_seeds)


def train(learner: TabularTD, hyperparams=None,
          on_chunk: Callable[[dict, float], None] | None = None):
    """Train every seed of ``learner.run`` chunk by chunk from the host (for progress bars).

    ``on_chunk(metrics, elapsed_s)`` receives numpy arrays of shape [num_seeds] after every
    chunk. The result equals ``jax.vmap(learner)(seed_keys(run))``.

    Returns:
      (final TDState with a leading seed axis, numpy metrics dict of [num_seeds, num_evals],
      the layout of ``jax.vmap(learner)``).
    """
    hyperparams = traced_hyperparams(learner.config) if hyperparams is None else hyperparams
    init = jax.jit(jax.vmap(learner.init, in_axes=(0, None)))
    chunk = jax.jit(jax.vmap(learner.chunk, in_axes=(0, None)), donate_argnums=0)
    start = time.perf_counter()
    st = init(seed_keys(learner.run), hyperparams)
    history = []
    for _ in range(learner.run.num_evals):
        st, metrics = chunk(st, hyperparams)
        metrics = jax.device_get(metrics)
        history.append(metrics)
        if on_chunk is not None:
            on_chunk(metrics, time.perf_counter() - start)
    stacked = {k: np.stack([m[k] for m in history], axis=1) for k in history[0]}
    return st, stacked
