import os
import tempfile

import jax

# One persistent compilation cache for the whole test session (fresh each session), so
# the many short runs of the same configuration compile once; subprocesses share it.
_CACHE = tempfile.mkdtemp(prefix="qlearn-test-cache-")
os.environ["QLEARN_CACHE_DIR"] = _CACHE
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
