"""JAX's persistent compilation cache, so that repeat runs skip compiling."""

from __future__ import annotations

import os
from pathlib import Path

import jax


def enable_compilation_cache(path: str | None = None) -> None:
    """Use JAX's persistent compilation cache so repeat runs skip compiling; the JAX-native
    loop keeps its traced programs in the same folder (``qlearn-programs/``, see
    ``qlearn.loops.program_cache``), so they skip tracing and lowering as well.

    The folder is ``path``, else $QLEARN_CACHE_DIR, else ~/.cache/qlearn/jax; set
    QLEARN_CACHE_DIR to an empty string to disable it.
    """
    path = path if path is not None else os.environ.get(
        "QLEARN_CACHE_DIR", str(Path.home() / ".cache" / "qlearn" / "jax"))
    if not path:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
