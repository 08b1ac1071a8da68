"""The optimiser every deep agent builds: global-norm clipping, then Adam (or RAdam),
then the step size, constant or decaying linearly to 0 over the run's gradient steps.
Every float (clipping threshold, epsilon, step size) is a traced hyperparameter."""

from __future__ import annotations

import jax.numpy as jnp
import optax


def make(hyperparams, kind: str = "adam", decay: bool = False,
         total_updates: int = 1) -> optax.GradientTransformation:
    """clip_by_global_norm(max_grad_norm) -> Adam/RAdam(adam_eps) -> -learning_rate, times
    max(1 - count / total_updates, 0) with ``decay`` (count: gradient steps taken)."""
    scale = (optax.scale_by_radam(eps=hyperparams["adam_eps"]) if kind == "radam"
             else optax.scale_by_adam(eps=hyperparams["adam_eps"]))
    if decay:
        total = max(1, int(total_updates))
        step_size = optax.scale_by_schedule(
            lambda count: -hyperparams["learning_rate"]
            * jnp.maximum(1.0 - count / total, 0.0))
    else:
        step_size = optax.scale(-hyperparams["learning_rate"])
    return optax.chain(optax.clip_by_global_norm(hyperparams["max_grad_norm"]), scale,
                       step_size)
