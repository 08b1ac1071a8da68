"""The networks and normalisations a config can name, and which combinations exist, in a
module that imports nothing (configs validate without loading Flax or JAX). The modules
themselves: ``qlearn.networks.catalog``."""

from __future__ import annotations

NETWORKS = ("mlp", "minatar_cnn", "nature_cnn")
NORMS = ("none", "layer_norm", "batch_norm")


def check_norm(name: str, norm: str) -> str | None:
    """Why network ``name`` cannot take normalisation ``norm`` (None if it can)."""
    if norm not in NORMS:
        return f"allowed: {', '.join(NORMS)}"
    if norm != "none" and name == "nature_cnn":
        return "is available for the mlp and minatar_cnn networks only"
    return None
