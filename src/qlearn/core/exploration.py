"""Exploration policies over discrete actions, for one state (vmap to batch).

Each ``*_probs`` function gives the full action distribution, so the probability of the
action taken can be stored with the transition (off-policy corrections need it).

Two epsilon-greedy forms are offered, with distinct names:

* ``epsilon_greedy_probs``: greedy with probability 1 - eps; each OTHER action with
  probability eps / (|A| - 1). The random draw never lands on the greedy action, so eps
  is exactly the probability of not acting greedily. This is qlearn's default.
* ``epsilon_greedy_mixture_probs``: the papers' form (Sutton & Barto 2nd ed., section
  5.4; the DQN paper, rlax's ``epsilon_greedy``, CleanRL, SB3) that draws uniformly over
  ALL actions with probability eps, so the greedy action has probability
  1 - eps + eps / |A| and each other eps / |A| (with a unique maximum; ties are broken
  as below, which libraries do differently).

The two are the same distribution at different epsilons:

    epsilon_greedy(eps) = epsilon_greedy_mixture(eps |A| / (|A| - 1)),
    epsilon_greedy_mixture(eps') = epsilon_greedy(eps' (|A| - 1) / |A|).

So an epsilon copied from a paper's config explores slightly more under
``epsilon_greedy`` (e.g. |A| = 4, eps = 0.1: greedy 0.9 here, 0.925 in the paper); use
``epsilon_greedy_mixture`` (or eps (|A| - 1) / |A|) to reproduce it.

Ties in Q are broken towards the lowest action index (``jnp.argmax``).

``ez_greedy_step`` is temporally extended epsilon-greedy (epsilon-z-greedy, Dabney,
Ostrovski and Barreto 2021): its random choice is an action held for a drawn number of
steps, so it carries an option (held action, steps left) from one step to the next and
has no ``*_probs`` form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qlearn.core.choices import EXPLORATIONS



def greedy_probs(q):
    """One-hot distribution on argmax q (lowest index on ties). q: [num_actions]."""
    return jax.nn.one_hot(jnp.argmax(q), q.shape[-1], dtype=q.dtype)


def epsilon_greedy_probs(q, epsilon):
    """pi(a) = 1 - eps for a = argmax q, eps / (|A| - 1) for every other action.

    Equal to ``epsilon_greedy_mixture_probs(q, eps |A| / (|A| - 1))`` (module docstring).
    With a single action the distribution is [1].

    Args:
      q: [num_actions] action values (ties: lowest index is greedy).
      epsilon: scalar in [0, 1], the probability of not acting greedily.
    Returns:
      [num_actions] probabilities.
    """
    num_actions = q.shape[-1]
    if num_actions == 1:
        return jnp.ones_like(q)
    greedy = greedy_probs(q)
    other = epsilon / (num_actions - 1)
    return greedy * (1.0 - epsilon) + (1.0 - greedy) * other


def epsilon_greedy_mixture_probs(q, epsilon):
    """pi(a) = (1 - eps) * [a = argmax q] + eps / |A| (uniform draw may hit the greedy action).

    Sutton & Barto's (2nd ed., 5.4) and rlax's epsilon-greedy; equal to
    ``epsilon_greedy_probs(q, eps (|A| - 1) / |A|)``.

    Args:
      q: [num_actions] action values (ties: lowest index is greedy).
      epsilon: scalar in [0, 1], the probability of the uniform draw.
    Returns:
      [num_actions] probabilities.
    """
    num_actions = q.shape[-1]
    return (1.0 - epsilon) * greedy_probs(q) + epsilon / num_actions


def boltzmann_probs(q, temperature):
    """Softmax policy pi(a) = exp(q[a] / T) / sum_b exp(q[b] / T). temperature T > 0."""
    return jax.nn.softmax(q / temperature)


def policy_probs(kind: str, q, parameter):
    """Dispatch on ``kind`` (static): parameter is eps for the greedy forms, T for boltzmann."""
    if kind == "ez_greedy":
        raise ValueError("exploration: 'ez_greedy' carries an option between steps; "
                         "use ez_greedy_step")
    if kind == "epsilon_greedy":
        return epsilon_greedy_probs(q, parameter)
    if kind == "epsilon_greedy_mixture":
        return epsilon_greedy_mixture_probs(q, parameter)
    if kind == "boltzmann":
        return boltzmann_probs(q, parameter)
    raise ValueError(f"exploration: {kind!r} is not one of {EXPLORATIONS}")


def sample_action(key, probs):
    """Draw a ~ probs and return (a, probs[a]).

    The draw ``jax.random.choice(key, |A|, p=probs)`` makes (the first action whose
    cumulative probability reaches total * (1 - u), u ~ U[0, 1)), with the search done as
    one comparison over the actions: jnp.searchsorted's default method is a loop, which
    XLA's CPU runtime runs as a nested loop in every acting step.

    Args:
      key: PRNG key.
      probs: [num_actions] distribution.
    Returns:
      (int32 action, probability of that action).
    """
    cumulative = jnp.cumsum(probs)
    point = cumulative[-1] * (1.0 - jax.random.uniform(key, (), cumulative.dtype))
    action = jnp.searchsorted(cumulative, point, method="compare_all").astype(jnp.int32)
    return action, probs[action]


def zeta_duration(key, exponent, max_duration: int):
    """A duration n in 1..max_duration with P(n) proportional to n^-exponent (the zeta
    distribution truncated at ``max_duration``, a static int; exponent 2 is the paper's)."""
    n = jnp.arange(1, max_duration + 1, dtype=jnp.float32)
    return (jax.random.categorical(key, -exponent * jnp.log(n)) + 1).astype(jnp.int32)


def ez_greedy_step(key, q, held_action, steps_left, epsilon, exponent, max_duration: int):
    """One step of epsilon-z-greedy for one state (Dabney et al. 2021).

    While an option runs (``steps_left`` > 0) its action is taken again. Otherwise, with
    probability ``epsilon`` a new option starts: an action drawn uniformly from all
    actions (the paper's form), taken now and held for n - 1 more steps, n ~
    ``zeta_duration``; else the greedy action (one step, no option).

    Args:
      key: PRNG key.
      q: [num_actions] action values.
      held_action: the action of the option carried in (int32 scalar).
      steps_left: env steps left of that option (int32 scalar; 0: no option held).
      epsilon: probability of starting an option when none runs.
      exponent: the exponent of the duration distribution (see ``zeta_duration``).
      max_duration: the longest duration it draws (see ``zeta_duration``).
    Returns:
      (int32 action, which is also the option's held action from here; its probability
      given the carried option: 1 while an option runs, else that of the mixture
      epsilon-greedy draw; int32 steps the option has left after this one).
    """
    start_key, action_key, duration_key = jax.random.split(key, 3)
    running = steps_left > 0
    start = jnp.logical_and(jnp.logical_not(running), jax.random.uniform(start_key) < epsilon)
    random_action = jax.random.randint(action_key, (), 0, q.shape[-1], jnp.int32)
    action = jnp.where(running, held_action,
                       jnp.where(start, random_action, jnp.argmax(q).astype(jnp.int32)))
    prob = jnp.where(running, 1.0, epsilon_greedy_mixture_probs(q, epsilon)[action])
    left = jnp.where(running, steps_left - 1,
                     jnp.where(start, zeta_duration(duration_key, exponent, max_duration) - 1,
                               0))
    return action, prob.astype(q.dtype), left.astype(jnp.int32)


def gaussian_or_uniform_action(key, greedy_action, low, high, noise_std, epsilon):
    """Continuous-action exploration for one state (QT-Opt, Kalashnikov et al. 2018).

    With probability ``epsilon`` a uniform draw from the box [low, high]; otherwise the
    greedy action plus N(0, noise_std^2) noise per dimension, clipped to the box.

    Args:
      key: PRNG key.
      greedy_action: [D] the (approximate) argmax action.
      low: [D] lower bounds.
      high: [D] upper bounds.
      noise_std: scalar or [D] standard deviation of the Gaussian noise.
      epsilon: scalar probability of the uniform draw.
    Returns:
      [D] action inside the box.
    """
    choose_key, noise_key, uniform_key = jax.random.split(key, 3)
    noisy = jnp.clip(greedy_action + noise_std * jax.random.normal(
        noise_key, greedy_action.shape), low, high)
    uniform = jax.random.uniform(uniform_key, greedy_action.shape, minval=low, maxval=high)
    return jnp.where(jax.random.uniform(choose_key) < epsilon, uniform, noisy)
