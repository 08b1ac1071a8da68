"""Dynamic programming on a known finite MDP (Bellman 1957; Howard 1960; Sutton & Barto
2018, ch. 4), exact in float64 NumPy on the host.

With termination a property of the transition (see ``qlearn.envs.toy_text``), the
Bellman equations read

    Q^pi(s, a) = R(s, a) + gamma * sum_s' C(s, a, s') V^pi(s'),   V^pi(s) = sum_a pi(a|s) Q^pi(s, a)
    V*(s)      = max_a [ R(s, a) + gamma * sum_s' C(s, a, s') V*(s') ]

where C = ``mdp.continuation`` is P(s' | s, a) over the outcomes that do NOT end the
episode. gamma = 1 is allowed on episodic tasks: V^pi is then finite exactly when pi
ends the episode with probability 1 from every state (a "proper" policy; Bertsekas &
Tsitsiklis 1996). Evaluating a policy that never terminates from some state under
gamma = 1 raises ``PlanningError`` (one line naming gamma), whether solved exactly (the
matrix I - C_pi would be singular) or iteratively (the sweep would not converge).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qlearn.errors import ConfigError
from qlearn.tabular.mdp import MDP, as_probs
from qlearn.tabular.td_config import EVALUATIONS


class PlanningError(ConfigError):
    """Policy evaluation or value iteration cannot converge for this gamma (a
    ConfigError, so the CLI prints it as one line naming --gamma and exits 2)."""

    def __init__(self, gamma, reason: str):
        super().__init__("gamma", float(gamma), reason)


def _state_label(mdp: MDP, s: int) -> str:
    if mdp.grid_shape is None:
        return f"state {s}"
    row, col = divmod(s, mdp.grid_shape[1])
    return f"state {s} (row {row}, col {col})"


def policy_model(mdp: MDP, policy) -> tuple[np.ndarray, np.ndarray]:
    """The Markov reward process of a policy: (C_pi [S, S], r_pi [S]).

    C_pi(s, s') = sum_a pi(a|s) C(s, a, s');  r_pi(s) = sum_a pi(a|s) R(s, a).
    """
    probs = as_probs(mdp, policy)
    return (np.einsum("sa,sat->st", probs, mdp.continuation),
            (probs * mdp.expected_reward).sum(-1))


def non_terminating_states(mdp: MDP, policy) -> np.ndarray:
    """[S] bool: states from which ``policy`` never ends the episode (probability 0 of
    ever taking a terminating outcome). Empty exactly when the policy is proper.

    Computed by reachability: a state terminates if it can end the episode in one step,
    or can reach such a state through positive-probability transitions.
    """
    c_pi, _ = policy_model(mdp, policy)
    edges = c_pi > 0
    ends = c_pi.sum(-1) < 1.0 - 1e-12
    reaches = ends.copy()
    while True:
        new = edges[:, reaches].any(axis=1) & ~reaches
        if not new.any():
            return ~reaches
        reaches |= new


def _require_termination(mdp: MDP, policy, gamma: float, what: str = "the policy") -> None:
    if gamma < 1.0:
        return
    stuck = np.flatnonzero(non_terminating_states(mdp, policy))
    if stuck.size:
        raise PlanningError(gamma, (
            f"{what} never ends the episode from {stuck.size} of {mdp.num_states} states "
            f"(e.g. {_state_label(mdp, int(stuck[0]))}), so its value under gamma = 1 does "
            f"not converge; use gamma < 1 or a policy that reaches a terminal state"))


def policy_evaluation(mdp: MDP, policy, gamma: float, method: str = "exact",
                      tol: float = 1e-12, max_iterations: int = 100_000) -> np.ndarray:
    """V^pi for a deterministic [S] or stochastic [S, A] policy.

    "exact" solves (I - gamma C_pi) V = r_pi; "iterative" repeats the synchronous sweep
    V <- r_pi + gamma C_pi V from V = 0 until max |change| < tol (Sutton & Barto 2018, 4.1).

    Args:
      mdp: the model.
      policy: [S] int actions or [S, A] probabilities.
      gamma: discount in [0, 1].
      method: "exact" or "iterative".
      tol: stopping threshold of the iterative sweep.
      max_iterations: sweeps before the iterative method gives up.
    Returns:
      [S] float64 state values.
    Raises:
      PlanningError: gamma = 1 and the policy does not terminate from every state, or the
        iterative sweep did not converge within max_iterations.
    """
    if method not in EVALUATIONS:
        raise ValueError(f"method: {method!r} is not one of {EVALUATIONS}")
    _require_termination(mdp, policy, gamma)
    c_pi, r_pi = policy_model(mdp, policy)
    if method == "exact":
        return np.linalg.solve(np.eye(mdp.num_states) - gamma * c_pi, r_pi)
    v = np.zeros(mdp.num_states)
    for _ in range(max_iterations):
        new = r_pi + gamma * c_pi @ v
        change = np.max(np.abs(new - v))
        v = new
        if change < tol:
            return v
    raise PlanningError(gamma, f"iterative policy evaluation did not converge to {tol:g} in "
                        f"{max_iterations} sweeps (last change {change:.3g})")


def q_from_v(mdp: MDP, v, gamma: float) -> np.ndarray:
    """One-step look-ahead Q(s, a) = R(s, a) + gamma * sum_s' C(s, a, s') V(s'). [S, A]."""
    cont = mdp.prob * ~mdp.terminated
    return mdp.expected_reward + gamma * (cont * np.asarray(v)[mdp.next_state]).sum(-1)


def policy_q(mdp: MDP, policy, gamma: float, method: str = "exact") -> np.ndarray:
    """Q^pi [S, A]: look-ahead of V^pi (raises PlanningError like ``policy_evaluation``)."""
    return q_from_v(mdp, policy_evaluation(mdp, policy, gamma, method), gamma)


def greedy_policy(q, previous=None, tol: float = 1e-9) -> np.ndarray:
    """Policy improvement's argmax: [S] int.

    pi'(s) = argmax_a q[s, a], keeping ``previous[s]`` when it is within ``tol`` of the
    maximum (so policy iteration stops on ties instead of cycling), else the lowest index.
    """
    q = np.asarray(q)
    best = np.argmax(q, axis=-1)
    if previous is None:
        return best
    previous = np.asarray(previous)
    keep = q[np.arange(q.shape[0]), previous] >= q.max(-1) - tol
    return np.where(keep, previous, best)


def policy_improvement(mdp: MDP, v, gamma: float, previous=None) -> tuple[np.ndarray, np.ndarray]:
    """Greedy policy of V (Howard 1960): returns (pi' [S] int, Q [S, A])."""
    q = q_from_v(mdp, v, gamma)
    return greedy_policy(q, previous), q


def _towards_termination(mdp: MDP, allowed: np.ndarray):
    """Grow the set of states that can end the episode using only ``allowed`` [S, A]
    actions, recording in each state an allowed action that moves into the set (or ends
    the episode). Returns (policy [S] int, done [S] bool)."""
    cont = mdp.continuation  # [S, A, S']
    ends = (cont.sum(-1) < 1.0 - 1e-12) & allowed  # [S, A]
    policy = np.zeros(mdp.num_states, np.int64)
    done = ends.any(-1)
    policy[done] = np.argmax(ends[done], axis=-1)
    while not done.all():
        towards = (cont[:, :, done] > 0).any(-1) & allowed & ~done[:, None]  # [S, A]
        new = towards.any(-1)
        if not new.any():
            break
        policy[new] = np.argmax(towards[new], axis=-1)
        done |= new
    return policy, done


def proper_policy(mdp: MDP) -> np.ndarray:
    """A deterministic policy that ends the episode with probability 1 from every state:
    in each state an action that moves towards (or into) termination with positive
    probability, found by growing the set of states that can terminate.

    Raises:
      PlanningError: some state cannot end the episode under any policy (then gamma = 1
        has no finite values there).
    """
    policy, done = _towards_termination(mdp, np.ones((mdp.num_states, mdp.num_actions), bool))
    if not done.all():
        stuck = np.flatnonzero(~done)
        raise PlanningError(1.0, f"no policy ends the episode from {stuck.size} states "
                            f"(e.g. {_state_label(mdp, int(stuck[0]))}); use gamma < 1")
    return policy


def optimal_policy(mdp: MDP, q, gamma: float, tol: float = 1e-9) -> np.ndarray:
    """A deterministic policy greedy in Q* ([S, A]); under gamma = 1 a PROPER one.

    Under gamma = 1 a plain argmax can pick an action that never ends the episode and
    loses nothing in Q* (e.g. bumping into a wall on a sparse-reward grid: Q*(s, bump) =
    V*(s)) although the policy that repeats it has value 0. So among the actions within
    ``tol`` of the maximum it takes one that moves towards termination, where one exists
    (lowest-index argmax elsewhere). For gamma < 1 it is the lowest-index argmax.
    """
    q = np.asarray(q)
    best = np.argmax(q, axis=-1)
    if gamma < 1.0:
        return best
    allowed = q >= q.max(-1, keepdims=True) - tol
    policy, done = _towards_termination(mdp, allowed)
    return np.where(done, policy, best)


@dataclass
class PolicyIterationStep:
    """One evaluated policy of policy iteration: pi_k [S] int and V^{pi_k} [S]."""

    policy: np.ndarray
    v: np.ndarray
    num_changed: int  # states whose action changed from pi_{k-1} (0 for k = 0)


@dataclass
class PolicyIterationResult:
    """Outcome of ``policy_iteration``.

    Attributes:
      policy: [S] int, the stable (optimal) policy.
      v: [S] its value V*.
      q: [S, A] its look-ahead Q*.
      history: every distinct policy evaluated, pi_0 first, the optimal one last.
    """

    policy: np.ndarray
    v: np.ndarray
    q: np.ndarray
    history: list[PolicyIterationStep] = field(default_factory=list)

    @property
    def num_iterations(self) -> int:
        """Improvement steps that changed the policy."""
        return len(self.history) - 1


def policy_iteration(mdp: MDP, gamma: float, initial_policy=None, evaluation: str = "exact",
                     max_iterations: int = 1_000) -> PolicyIterationResult:
    """Policy iteration (Howard 1960): evaluate pi_k, improve greedily, until stable.

    V^{pi_{k+1}} >= V^{pi_k} in every state (policy improvement theorem), and with
    finitely many deterministic policies it stops.

    Args:
      mdp: the model.
      gamma: discount in [0, 1].
      initial_policy: [S] int pi_0; default all-zeros for gamma < 1 and
        ``proper_policy(mdp)`` for gamma = 1 (which must start from a proper policy).
      evaluation: "exact" or "iterative" policy evaluation.
      max_iterations: improvement steps before giving up (a safeguard).
    Returns:
      PolicyIterationResult.
    Raises:
      PlanningError: gamma = 1 and pi_0 does not terminate from every state.
    """
    if initial_policy is None:
        policy = proper_policy(mdp) if gamma >= 1.0 else np.zeros(mdp.num_states, np.int64)
    else:
        policy = np.asarray(initial_policy, np.int64)
    v = policy_evaluation(mdp, policy, gamma, evaluation)
    history = [PolicyIterationStep(policy.copy(), v, 0)]
    for _ in range(max_iterations):
        new_policy, q = policy_improvement(mdp, v, gamma, previous=policy)
        changed = int((new_policy != policy).sum())
        if changed == 0:
            return PolicyIterationResult(policy, v, q, history)
        policy = new_policy
        v = policy_evaluation(mdp, policy, gamma, evaluation)
        history.append(PolicyIterationStep(policy.copy(), v, changed))
    raise PlanningError(gamma, f"policy iteration did not stabilise in {max_iterations} steps")


@dataclass
class ValueIterationResult:
    """Outcome of ``value_iteration``: v [S] (V*), q [S, A] (Q*), policy [S] greedy in q
    (``optimal_policy``: proper under gamma = 1), num_iterations sweeps, and residuals [num_iterations] (max |V_{k+1} - V_k|)."""

    v: np.ndarray
    q: np.ndarray
    policy: np.ndarray
    num_iterations: int
    residuals: np.ndarray


def value_iteration(mdp: MDP, gamma: float, tol: float = 1e-10,
                    max_iterations: int = 100_000, v0=None) -> ValueIterationResult:
    """Value iteration (Bellman 1957): V_{k+1}(s) = max_a [R(s, a) + gamma sum_s' C(s, a, s') V_k(s')].

    Stops when max |V_{k+1} - V_k| < tol; for gamma < 1 then
    ||V_{k+1} - V*||_inf <= gamma tol / (1 - gamma).

    Args:
      mdp: the model.
      gamma: discount in [0, 1].
      tol: stopping threshold on the sup-norm change.
      max_iterations: sweeps before giving up.
      v0: [S] initial values (default 0).
    Returns:
      ValueIterationResult.
    Raises:
      PlanningError: no convergence within max_iterations (under gamma = 1: values that
        grow without bound, e.g. a reward cycle that never terminates).
    """
    v = np.zeros(mdp.num_states) if v0 is None else np.asarray(v0, float).copy()
    residuals = []
    for _ in range(max_iterations):
        q = q_from_v(mdp, v, gamma)
        new = q.max(-1)
        residual = float(np.max(np.abs(new - v)))
        residuals.append(residual)
        v = new
        if residual < tol:
            q = q_from_v(mdp, v, gamma)
            return ValueIterationResult(v, q, optimal_policy(mdp, q, gamma), len(residuals),
                                        np.asarray(residuals))
    raise PlanningError(gamma, f"value iteration did not converge to {tol:g} in "
                        f"{max_iterations} sweeps (last change {residual:.3g})")


def finite_horizon_return(mdp: MDP, policy, horizon: int | None = None) -> float:
    """Expected undiscounted return of ``policy`` within the time limit, from the start
    distribution: start_prob . V_T with V_0 = 0, V_{k+1} = r_pi + C_pi V_k and
    T = ``horizon`` (default mdp.max_steps_in_episode). What greedy evaluation episodes
    average to, without their noise."""
    c_pi, r_pi = policy_model(mdp, policy)
    v = np.zeros(mdp.num_states)
    for _ in range(mdp.max_steps_in_episode if horizon is None else horizon):
        v = r_pi + c_pi @ v
    return float(mdp.start_prob @ v)
