"""The optimiser every deep agent builds: global-norm clipping, then Adam (RAdam or
RMSProp), then the step size, constant or decaying linearly to 0 over the run's gradient
steps. Every float (clipping threshold, epsilon, step size) is a traced hyperparameter.

RMSProp is the centered form of the DQN papers (Mnih et al. 2015; Young & Tian's MinAtar
agents): the gradient over sqrt(E[g^2] - E[g]^2) + eps, both averages decaying by 0.95
per step from 0, with eps outside the square root as in PyTorch's ``RMSprop``; there eps
is a floor on the denominator (Young & Tian's 0.01), not Adam's 1e-8 guard."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

RMSPROP_DECAY = 0.95  # the squared-gradient average's decay (Mnih et al.; Young & Tian)


def make(hyperparams, kind: str = "adam", decay: bool = False,
         total_updates: int = 1) -> optax.GradientTransformation:
    """clip_by_global_norm(max_grad_norm) -> Adam/RAdam/RMSProp(adam_eps) ->
    -learning_rate, times max(1 - count / total_updates, 0) with ``decay`` (count: gradient
    steps taken)."""
    eps = hyperparams["adam_eps"]
    scale = {"adam": lambda: optax.scale_by_adam(eps=eps),
             "radam": lambda: optax.scale_by_radam(eps=eps),
             "rmsprop": lambda: optax.scale_by_stddev(decay=RMSPROP_DECAY, eps=eps,
                                                      eps_in_sqrt=False)}[kind]()
    if decay:
        step_size = optax.scale_by_schedule(
            lambda count: -_decayed(hyperparams, count, total_updates))
    else:
        step_size = optax.scale(-hyperparams["learning_rate"])
    return optax.chain(optax.clip_by_global_norm(hyperparams["max_grad_norm"]), scale,
                       step_size)


def _decayed(hyperparams, count, total_updates: int):
    """learning_rate x max(1 - count / total_updates, 0)."""
    return hyperparams["learning_rate"] * jnp.maximum(
        1.0 - count / max(1, int(total_updates)), 0.0)


def current_rate(hyperparams, opt_state, decay: bool = False, total_updates: int = 1):
    """The step size ``make``'s optimiser (same ``decay`` and ``total_updates``) applies
    at its next update from ``opt_state``: learning_rate, or its decayed value after the
    gradient steps the state has counted."""
    if not decay:
        return jnp.asarray(hyperparams["learning_rate"], jnp.float32)
    is_schedule = lambda node: isinstance(node, optax.ScaleByScheduleState)
    [schedule] = [node for node in jax.tree_util.tree_leaves(opt_state, is_leaf=is_schedule)
                  if is_schedule(node)]
    return jnp.asarray(_decayed(hyperparams, schedule.count, total_updates), jnp.float32)
