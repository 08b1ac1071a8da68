"""Traced programs kept on disk, so that a repeat run skips tracing and lowering too.

JAX's persistent compilation cache (``qlearn.experiment.compile_cache``) keeps XLA's
compiled executables, but every new process still traces the Python functions and lowers
them to StableHLO before it can look an executable up: for the default CartPole run on a
2-core CPU that is about 3.5 s of the 5 s between the imports and the first chunk.
``cached_jit`` keeps the lowered program itself (``jax.export``, serialised) in
``<compilation cache dir>/qlearn-programs``; a later process reads it back and goes
straight to compiling, which the compilation cache answers.

A program file is found by a digest of everything its trace depends on: a key from the
caller (the loop passes its configs), the structure, shapes and dtypes of the arguments,
the jit options, qlearn's own source files, the versions of JAX, jaxlib, Flax, Optax,
gymnax and Gymnasium, JAX's configuration, the backend and XLA_FLAGS. The stored program
is the one ``jax.jit`` would run (the first run runs it too), so a run computes the same
bits whether it traced or read its program. Without a compilation cache directory, with
no key, or where JAX cannot export the function, ``cached_jit`` is plain ``jax.jit``.

``compile_ahead`` traces and compiles a program on a background thread from the shapes of
its arguments, so that a loop can compile its chunk while its init compiles and runs:
XLA releases the GIL while it compiles, and tracing is Python on the other core.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import hashlib
import importlib
import importlib.metadata
import io
import os
import pickle
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import jax
import numpy as np
from jax import export

from qlearn.errors import QlearnWarning

FOLDER = "qlearn-programs"


def cached_jit(fn, name: str, key: str | None, donate_argnums=(), **jit_options):
    """``jax.jit(fn, donate_argnums=..., **jit_options)`` with every argument placed on
    the default device (``in_shardings``, unless given), whose traced program is read
    from (or written to) the program cache when ``key`` is given and a compilation cache
    directory is set. ``name`` labels the file; ``key`` must determine everything ``fn``
    closes over. Positional arguments only.

    The result's ``shapes(*args)`` is ``jax.eval_shape`` of the call (shapes and dtypes of
    the outputs, nothing computed), read from the same program: a run that asks for its
    state's shapes before making the state traces once, or not at all when warm. Its
    ``compile_ahead(*args)`` starts the trace and compile in the background (see above);
    its ``jitted`` is the plain ``jax.jit`` of ``fn`` with these options (for timing a
    trace, lower and compile outside the program cache)."""
    donate = (donate_argnums,) if isinstance(donate_argnums, int) else tuple(donate_argnums)
    # every argument placed on the one device: the loop's state is committed to it (the
    # output of a program), its floats and plans are not, and a program compiled ahead
    # from shapes alone must meet the call's placement to be found again
    jit_options = {"in_shardings": _one_device(), **jit_options}
    folder = _folder()
    plain = jax.jit(fn, donate_argnums=donate, **jit_options)
    programs, ahead, lock = {}, [], threading.Lock()

    def lookup(args):
        leaves, in_tree = jax.tree.flatten(args)
        avals = tuple((np.shape(x), str(_dtype(x))) for x in leaves)
        signature = (in_tree, avals)
        with lock:  # one trace per signature, whichever thread asks first
            if signature not in programs:
                programs[signature] = _program(fn, plain, name, key, folder, args, leaves,
                                               in_tree, donate, jit_options)
        return leaves, programs[signature]

    def exported(args):
        """(the jitted flat program, its output tree, its flat output shapes, the flat
        arguments), or (``plain``, None, None, ``args``) where nothing is exported."""
        if key is None or folder is None:
            return plain, None, None, args
        leaves, program = lookup(args)
        return (*program, leaves if program[1] is not None else args)

    def settle():
        """Wait for a compile ``compile_ahead`` started; one that failed is left to the
        call itself, which then meets the error in the caller's thread."""
        while ahead:
            try:
                ahead.pop().result()
            except Exception:  # noqa: BLE001 - the call below repeats the work and raises
                pass

    def call(*args):
        settle()
        run, out_tree, _, flat = exported(args)
        out = run(*flat)
        return out if out_tree is None else jax.tree.unflatten(out_tree, out)

    def shapes(*args):
        _, out_tree, out_shapes, _ = exported(args)
        if out_tree is None:
            return plain.eval_shape(*args)
        return jax.tree.unflatten(out_tree, out_shapes)

    def compile_ahead(*args):
        """Trace and compile for arguments shaped like ``args`` (arrays or
        ``jax.ShapeDtypeStruct``s) on a background thread; the first call with such
        arguments waits for it and then finds the executable in JAX's caches."""
        def work():
            run, _, _, flat = exported(args)
            run.lower(*jax.tree.map(_weak_spec, flat)).compile()

        settle()
        ahead.append(_background().submit(work))

    call.shapes, call.compile_ahead, call.jitted = shapes, compile_ahead, plain
    return call


@functools.lru_cache(maxsize=1)
def _background() -> concurrent.futures.ThreadPoolExecutor:
    return concurrent.futures.ThreadPoolExecutor(max_workers=2,
                                                 thread_name_prefix="qlearn-compile")


def _program(fn, plain, name, key, folder, args, leaves, in_tree, donate, jit_options):
    """(the jitted flat program, its output tree, its flat output shapes), or (``plain``,
    None, None) where the function cannot be exported."""
    specs = [_spec(x) for x in leaves]
    digest = hashlib.sha256(repr((name, key, str(in_tree), [(s.shape, str(s.dtype))
                                                           for s in specs],
                                  donate, sorted(jit_options.items()), _environment()))
                            .encode()).hexdigest()[:40]
    path = folder / f"{name}-{digest}.bin"
    # the flat program's donated inputs: every leaf of each donated argument
    flat_donate, start = [], 0
    for arg, value in enumerate(args):
        count = len(jax.tree.leaves(value))
        if arg in donate:
            flat_donate.extend(range(start, start + count))
        start += count
    exported, out_tree = _read(path)
    if exported is None:
        if path.with_suffix(".unsupported").exists():
            return plain, None, None
        tree = {}

        def flat(*flat_leaves):
            out, tree["out"] = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, flat_leaves)))
            return out

        try:
            exported = export.export(jax.jit(flat))(*specs)
            blob = _dumps((bytes(exported.serialize()), tree["out"]))
        except Exception:  # e.g. a host callback or a custom call export cannot keep
            _write(path.with_suffix(".unsupported"), b"")
            return plain, None, None
        out_tree = tree["out"]
        _write(path, blob)
    out_shapes = [jax.ShapeDtypeStruct(aval.shape, aval.dtype) for aval in exported.out_avals]
    return (jax.jit(exported.call, donate_argnums=tuple(flat_donate), **jit_options),
            out_tree, out_shapes)


def _spec(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(np.shape(x), _dtype(x))


def _weak_spec(x) -> jax.ShapeDtypeStruct:
    """``_spec`` keeping a weakly typed argument weak, as the call that follows sees it."""
    return jax.ShapeDtypeStruct(np.shape(x), _dtype(x),
                                weak_type=bool(getattr(x, "weak_type", False)))


def _one_device() -> jax.sharding.SingleDeviceSharding:
    device = jax.config.jax_default_device  # a device, a platform's name, or None
    if isinstance(device, str):
        device = jax.devices(device)[0]
    return jax.sharding.SingleDeviceSharding(device or jax.devices()[0])


def _dtype(x):
    return jax.dtypes.canonicalize_dtype(x.dtype if hasattr(x, "dtype") else np.result_type(x))


def _class(module: str, qualname: str):
    """The class ``module.qualname``, from its module as already loaded where it is."""
    found = sys.modules.get(module) or importlib.import_module(module)
    for part in qualname.split("."):
        found = getattr(found, part)
    return found


class _Pickler(pickle.Pickler):
    """Names each class by ``_class``: the tree of a program's output holds gymnax's
    env-state classes, whose modules qlearn loads without their package's ``__init__``
    (``qlearn.envs.gymnax_modules``); pickle's own lookup by name would import the package
    (every env gymnax has, seaborn's among them) when writing and when reading."""

    def reducer_override(self, obj):
        if isinstance(obj, type) and obj.__module__ != "builtins":
            return _class, (obj.__module__, obj.__qualname__)
        return NotImplemented


def _dumps(obj) -> bytes:
    buffer = io.BytesIO()
    _Pickler(buffer).dump(obj)
    return buffer.getvalue()


# A program file is MAGIC, the SHA-256 of the payload, then the payload (the pickled
# serialised program and its output tree): a damaged file is found before JAX lowers it
# (a flipped byte in the StableHLO would otherwise fail only at the first call).
MAGIC = b"qlearn-program-1\n"


def _read(path: Path):
    """(the exported program, its output tree) of ``path``, or (None, None) when there is
    none; a file that fails its checksum or does not load is deleted with a one-line
    QlearnWarning, so that the program is traced and compiled again."""
    try:
        data = path.read_bytes()
    except OSError:  # missing (the usual case) or unreadable: trace
        return None, None
    try:
        payload = data[len(MAGIC) + 32:]
        if data[:len(MAGIC)] != MAGIC or \
                hashlib.sha256(payload).digest() != data[len(MAGIC):len(MAGIC) + 32]:
            raise ValueError("checksum mismatch")
        blob, out_tree = pickle.loads(payload)
        return export.deserialize(bytearray(blob)), out_tree
    except Exception:  # noqa: BLE001 - damaged, truncated, or another format
        with contextlib.suppress(OSError):
            path.unlink()
        warnings.warn(f"program cache entry {path} was damaged; deleted it, compiling "
                      f"again", QlearnWarning, stacklevel=2)
        return None, None


def _write(path: Path, data: bytes) -> None:
    """Write ``data`` with its checksum to ``path`` atomically; on an OSError (a
    read-only or full cache folder) nothing is left behind, not even a partial file: the
    next run costs a trace, no more."""
    temp = None
    try:
        with tempfile.NamedTemporaryFile(dir=path.parent, delete=False) as f:
            temp = f.name
            f.write(MAGIC + hashlib.sha256(data).digest() + data)
        os.replace(temp, path)
    except OSError:
        if temp is not None:
            with contextlib.suppress(OSError):
                os.unlink(temp)


def _folder() -> Path | None:
    root = jax.config.jax_compilation_cache_dir
    if not root:
        return None
    folder = Path(root) / FOLDER
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return folder


def _environment() -> tuple:
    return (_installed(), jax.default_backend(), jax.devices()[0].device_kind,
            os.environ.get("XLA_FLAGS", ""),
            sorted((k, repr(v)) for k, v in jax.config.values.items()))


@functools.lru_cache(maxsize=1)
def _installed() -> tuple:
    """qlearn's source files (a digest) and the versions of what its traces call."""
    digest = hashlib.sha256()
    package = Path(__file__).resolve().parents[1]
    for file in sorted(package.rglob("*.py")):
        digest.update(str(file.relative_to(package)).encode())
        digest.update(file.read_bytes())
    versions = []
    for dist in ("jax", "jaxlib", "flax", "optax", "gymnax", "gymnasium"):
        try:
            versions.append(importlib.metadata.version(dist))
        except importlib.metadata.PackageNotFoundError:
            versions.append(None)
    return digest.hexdigest(), tuple(versions), sys.version_info[:2]
