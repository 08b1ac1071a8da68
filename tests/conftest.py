import os
import tempfile

from qlearn.api import enable_compilation_cache

# One persistent compilation cache for the whole test session (fresh each session), so
# the many short runs of the same configuration compile once; subprocesses share it.
_CACHE = tempfile.mkdtemp(prefix="qlearn-test-cache-")
os.environ["QLEARN_CACHE_DIR"] = _CACHE
enable_compilation_cache(_CACHE)
