"""qlearn.loops.program_cache: traced programs read back from disk, same bits, no trace."""

import pickle
import sys
import threading
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from qlearn.loops import program_cache


@pytest.fixture
def cache_dir(tmp_path):
    """A fresh compilation cache directory for the test, the session's restored after."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    yield tmp_path
    jax.config.update("jax_compilation_cache_dir", before)


def _traced_twice(key="k", donate=()):
    """(outputs, traces) of two cached_jit functions built one after the other (two
    "processes"), and the files in the program folder."""
    traces = []

    def make_fn():  # a new function object each time, as in a new process
        def fn(x, tree):
            traces.append(1)
            return {"sum": x * 2.0 + tree["a"], "pair": (x, tree["b"] + 1)}
        return fn

    args = (jnp.arange(3.0), {"a": jnp.float32(0.5), "b": jnp.int32(4)})
    first = program_cache.cached_jit(make_fn(), "toy", key, donate_argnums=donate)(*args)
    traced_first = len(traces)
    second = program_cache.cached_jit(make_fn(), "toy", key, donate_argnums=donate)(*args)
    return first, second, traced_first, len(traces) - traced_first


@pytest.mark.unit
def test_a_second_process_reads_the_program_and_does_not_trace(cache_dir):
    first, second, traced_first, traced_second = _traced_twice()
    assert traced_first == 1 and traced_second == 0
    assert jax.tree.structure(first) == jax.tree.structure(second)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    np.testing.assert_array_equal(second["sum"], [0.5, 2.5, 4.5])
    assert second["pair"][1] == 5
    assert len(list((cache_dir / program_cache.FOLDER).glob("toy-*.bin"))) == 1


@pytest.mark.unit
def test_another_key_or_shape_is_another_program(cache_dir):
    _traced_twice("k1")
    _, _, traced_first, traced_second = _traced_twice("k2")
    assert (traced_first, traced_second) == (1, 0)
    calls = []
    f = program_cache.cached_jit(lambda x: calls.append(1) or x + 1, "shape", "k")
    f(jnp.zeros(2))
    f(jnp.zeros(3))
    f(jnp.zeros(2))
    assert len(calls) == 2
    assert len(list((cache_dir / program_cache.FOLDER).glob("*.bin"))) == 4


@pytest.mark.edge
@pytest.mark.parametrize("damage", ["replace", "flip"])
def test_a_damaged_program_file_is_deleted_traced_again_and_rewritten(cache_dir, damage):
    """A file that is not a program, or one whose StableHLO has a flipped byte (which JAX
    would reject only when lowering it: "Failed to deserialize StableHLO"), is deleted
    with one warning line and the program traced again."""
    from qlearn.errors import QlearnWarning

    _traced_twice()
    [path] = (cache_dir / program_cache.FOLDER).glob("toy-*.bin")
    if damage == "replace":
        path.write_bytes(b"not a program")
    else:
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    with pytest.warns(QlearnWarning, match="program cache entry .* was damaged"):
        _, second, traced_first, traced_second = _traced_twice()
    assert traced_first == 1 and traced_second == 0  # the first rewrote it
    np.testing.assert_array_equal(second["sum"], [0.5, 2.5, 4.5])
    assert path.read_bytes().startswith(program_cache.MAGIC)


@pytest.mark.edge
def test_a_full_cache_disk_leaves_no_partial_entry(cache_dir, monkeypatch):
    """A write that fails midway (ENOSPC) leaves nothing in the folder: the run goes on
    uncached, and no 0-byte or truncated entry is read back later."""
    import errno
    import tempfile

    real = tempfile.NamedTemporaryFile

    class Full:
        def __init__(self, **kwargs):
            self.file = real(**kwargs)
            self.name = self.file.name

        def __enter__(self):
            return self

        def write(self, data):
            self.file.write(data[:10])
            self.file.flush()
            raise OSError(errno.ENOSPC, "No space left on device")

        def __exit__(self, *exc):
            self.file.close()
            return False

    monkeypatch.setattr(program_cache.tempfile, "NamedTemporaryFile", Full)
    first, second, traced_first, traced_second = _traced_twice()
    assert (traced_first, traced_second) == (1, 1)  # nothing cached: both traced
    np.testing.assert_array_equal(second["sum"], [0.5, 2.5, 4.5])
    assert list((cache_dir / program_cache.FOLDER).iterdir()) == []


@pytest.mark.edge
def test_without_a_cache_dir_or_a_key_it_is_plain_jit(cache_dir):
    jax.config.update("jax_compilation_cache_dir", "")
    assert _traced_twice()[2:] == (1, 1)
    jax.config.update("jax_compilation_cache_dir", str(cache_dir))
    assert _traced_twice(key=None)[2:] == (1, 1)
    assert not list(cache_dir.rglob("*.bin"))


@pytest.mark.edge
def test_a_function_export_cannot_keep_falls_back_to_jit(cache_dir):
    seen = []

    def fn(x):
        jax.debug.callback(lambda v: seen.append(float(v)), x[0])
        return x + 1

    for _ in range(2):
        out = program_cache.cached_jit(fn, "callback", "k")(jnp.ones(2))
        jax.effects_barrier()
    np.testing.assert_array_equal(out, [2.0, 2.0])
    assert seen == [1.0, 1.0]
    assert list((cache_dir / program_cache.FOLDER).glob("callback-*.unsupported"))


@pytest.mark.unit
def test_shapes_are_eval_shape_read_from_the_same_program(cache_dir):
    traces = []

    def fn(x, tree):
        traces.append(1)
        return {"sum": x * 2.0 + tree["a"], "pair": (x.astype(jnp.int32), tree["b"] + 1)}

    args = (jnp.arange(3.0), {"a": jnp.float32(0.5), "b": jnp.int32(4)})
    expected = jax.eval_shape(fn, *args)
    traces.clear()
    first = program_cache.cached_jit(fn, "shapes", "k")
    assert first.shapes(*args) == expected
    first(*args)  # the program shapes() wrote runs: one trace in all
    assert len(traces) == 1
    second = program_cache.cached_jit(fn, "shapes", "k")
    assert second.shapes(*args) == expected and len(traces) == 1  # read back: no trace
    jax.config.update("jax_compilation_cache_dir", "")  # plain jit has shapes() too
    assert program_cache.cached_jit(fn, "shapes", "k").shapes(*args) == expected


@pytest.mark.unit
def test_donated_arguments_stay_donated(cache_dir):
    def fn(state, step):
        return {"w": state["w"] + step}

    for _ in range(2):  # write, then read
        state = {"w": jnp.ones(4)}
        out = program_cache.cached_jit(fn, "donate", "k", donate_argnums=0)(state,
                                                                           jnp.float32(1))
        np.testing.assert_array_equal(out["w"], 2.0)
        assert state["w"].is_deleted()


@pytest.fixture
def backend_compiles():
    """(program, thread) of each XLA compile during the test (JAX's backend-compile
    events)."""
    seen = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            seen.append((kwargs.get("fun_name", "?"), threading.current_thread().name))

    jax.monitoring.register_event_duration_secs_listener(listener)
    yield seen
    jax.monitoring.unregister_event_duration_listener(listener)


@pytest.mark.parametrize("folder", [True, False], ids=["program cache", "plain jit"])
@pytest.mark.unit
def test_a_program_compiled_ahead_from_shapes_is_not_compiled_again(cache_dir, folder,
                                                                     backend_compiles):
    if not folder:
        jax.config.update("jax_compilation_cache_dir", "")
    traces = []

    def fn(state, rate, plan):
        traces.append(1)
        return {"w": state["w"] * rate + plan[0]}, plan[1] + 1

    # as a loop's chunk meets them: a state committed to the device (the init program's
    # output is), floats and a plan made on the host (not committed), the state donated
    state = jax.device_put({"w": jnp.ones(4)}, jax.devices()[0])
    rate, plan = jnp.float32(0.5), (jnp.float32(1), jnp.int32(3))
    program = program_cache.cached_jit(fn, "ahead", "k", donate_argnums=0)
    backend_compiles.clear()
    program.compile_ahead(jax.eval_shape(lambda: state), rate, plan)
    out, count = program(state, rate, plan)
    ours = [thread for name, thread in backend_compiles if name in ("jit(fn)", "jit(call)")]
    assert len(ours) == 1 and ours[0].startswith("qlearn-compile")  # once, ahead
    assert len(traces) == 1
    np.testing.assert_array_equal(out["w"], 1.5)
    assert count == 4 and state["w"].is_deleted()


@pytest.mark.edge
def test_a_failed_compile_ahead_leaves_the_error_to_the_call(cache_dir):
    program = program_cache.cached_jit(lambda x: x.reshape(2, 3), "bad", "k")
    program.compile_ahead(jax.ShapeDtypeStruct((4,), jnp.float32))  # cannot reshape
    np.testing.assert_array_equal(program(jnp.zeros(6)), np.zeros((2, 3)))
    with pytest.raises(TypeError, match="reshape"):
        program(jnp.zeros(4))


@struct.dataclass
class _Held:
    value: jax.Array


@pytest.mark.unit
def test_a_tree_class_is_named_by_its_loaded_module_without_importing_it(monkeypatch):
    # gymnax's env-state classes live in modules qlearn loads without their package's
    # __init__; pickle's lookup by name would import the package (every gymnax env)
    module = types.ModuleType("qlearn_tests_not_importable.states")
    module._Held = _Held
    monkeypatch.setattr(_Held, "__module__", module.__name__)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    tree = jax.tree.structure(_Held(jnp.zeros(1)))
    with pytest.raises(pickle.PicklingError):
        pickle.dumps(tree)
    assert pickle.loads(program_cache._dumps(tree)) == tree


@pytest.mark.unit
def test_a_training_run_reads_its_programs_back_and_computes_the_same_bits(
        cache_dir, monkeypatch, backend_compiles):
    import qlearn
    from qlearn.loops import jax_native

    traces, init_traces = [], []
    chunk, init = jax_native.JaxNativeTrainer.chunk, jax_native.JaxNativeTrainer.init
    monkeypatch.setattr(jax_native.JaxNativeTrainer, "chunk",
                        lambda self, *a: traces.append(1) or chunk(self, *a))
    monkeypatch.setattr(jax_native.JaxNativeTrainer, "init",
                        lambda self, *a: init_traces.append(1) or init(self, *a))
    options = dict(env="CartPole-v1", seeds=2, total_steps=3_072, eval_period=1_024,
                   num_eval_episodes=2, learning_starts=1_024, hidden_sizes=(32,))

    def run():
        result = qlearn.train(**options)
        rows = [{k: v for k, v in row.items() if k != "wall_s"} for row in result.metrics]
        return repr(rows), jax.tree.leaves(result.params)  # repr: exact floats, nan == nan

    jax.config.update("jax_compilation_cache_dir", "")
    plain = run()
    jax.config.update("jax_compilation_cache_dir", str(cache_dir))
    traces.clear()
    init_traces.clear()
    backend_compiles.clear()
    written = run()
    assert traces
    assert len(init_traces) == 1  # the memory check's shapes and the state: one trace
    # init and chunk, each compiled once, on the background threads (compile_ahead)
    ours = [thread for name, thread in backend_compiles if name == "jit(call)"]
    assert len(ours) == 2 and all(t.startswith("qlearn-compile") for t in ours)
    traces.clear()
    init_traces.clear()
    read = run()
    assert not traces and not init_traces  # both programs came from their files
    assert len(list((cache_dir / program_cache.FOLDER).glob("*.bin"))) == 2  # init, chunk
    for other in (written, read):
        assert other[0] == plain[0]
        assert all(np.array_equal(a, b) for a, b in zip(other[1], plain[1]))
