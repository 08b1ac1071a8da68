import importlib.util
import os
import tempfile
from pathlib import Path

import pytest

from qlearn.api import enable_compilation_cache

# One persistent compilation cache for the whole test session (fresh each session), so
# the many short runs of the same configuration compile once; subprocesses share it.
_CACHE = tempfile.mkdtemp(prefix="qlearn-test-cache-")
os.environ["QLEARN_CACHE_DIR"] = _CACHE
enable_compilation_cache(_CACHE)

TIERS = ("unit", "edge", "learning")
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str):
    """The module ``benchmarks/<name>.py`` (benchmarks are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pytest_collection_modifyitems(session, config, items):
    """Refuse to run a test without a tier marker (the test tiers of docs/guide/layout.md):
    each test (or its module's pytestmark) names unit, edge or learning."""
    unmarked = [item.nodeid for item in items
                if not any(item.get_closest_marker(tier) for tier in TIERS)]
    if unmarked:
        raise pytest.UsageError(
            f"tests without a tier marker ({', '.join(TIERS)}): " + ", ".join(unmarked))


@pytest.fixture
def run_cli(capsys):
    """run_cli(argv) -> (exit status, stdout, stderr) of ``qlearn.cli.main(argv)`` in this
    process (argparse's usage errors exit through SystemExit; their status is returned)."""
    from qlearn.cli import main

    def run(argv):
        try:
            code = main([str(arg) for arg in argv])
        except SystemExit as exit_:
            code = exit_.code
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run


def assert_resume_is_exact(config, folder, interrupt_step: int, **options):
    """Train ``config`` whole, and again interrupted by SIGINT after the evaluation at
    ``interrupt_step`` and resumed; assert the final parameters are bit-identical and the
    metrics rows equal. Returns the uninterrupted run's TrainResult."""
    import os
    import signal

    import jax
    import numpy as np

    import qlearn
    from qlearn.errors import TrainingInterrupted

    whole = qlearn.train(config, out=folder / "whole", **options)

    def interrupt(rows):
        if rows[0]["step"] >= interrupt_step:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(TrainingInterrupted):
        qlearn.train(config, out=folder / "cut", on_chunk=interrupt, **options)
    resumed = qlearn.resume(folder / "cut")
    for a, b in zip(jax.tree_util.tree_leaves(whole.params),
                    jax.tree_util.tree_leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [r["eval_return_mean"] for r in resumed.metrics] == \
        [r["eval_return_mean"] for r in whole.metrics]
    return whole


@pytest.fixture(scope="module")
def ray_instance():
    """A local Ray instance with 2 CPUs for one test module (the sweeps' Ray backend),
    started from a new interpreter (ray_runtime.connect): ray.init here would fork this
    process, which has JAX's threads, with a Python preexec_fn."""
    ray = pytest.importorskip("ray")
    from qlearn.distributed import ray_runtime

    assert ray_runtime.connect("test", "ray_instance", num_cpus=2, log_to_driver=False)
    yield ray
    ray_runtime.shutdown()
