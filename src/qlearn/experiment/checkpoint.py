"""Checkpoint files: a pytree of arrays plus a JSON header, checksummed, written atomically.

File layout: the magic line ``QLEARN-CHECKPOINT 1``, a line with the SHA-256 of the
payload in hex, then the payload: msgpack (flax.serialization) of
``{"header": <JSON text>, "state": <state dict of the pytree>}``. A truncated or
bit-flipped file fails the checksum and is refused; a file whose arrays do not match the
expected tree (another config, env or version) is refused too, never silently loaded.
"""

from __future__ import annotations

import hashlib
import json
import re
import warnings
from pathlib import Path

import jax
import numpy as np
from flax import serialization, traverse_util

from qlearn.errors import CorruptFileError, QlearnWarning, RunFolderError
from qlearn.experiment.run_folder import write_atomic

MAGIC = b"QLEARN-CHECKPOINT 1\n"
# Leaves added to the state after format 1 was first written, by their last path
# component: a file without one (written by an earlier version) is read with zeros there.
# The bookkeeping's |TD error| sum only feeds the trackers, so a resume stays exact.
LATER_LEAVES = ("abs_td_sum",)
_STEP_FILE = re.compile(r"step_(\d+)\.ckpt$")


def dumps(tree, header: dict | None = None) -> bytes:
    """The bytes of a checkpoint file of ``tree`` (arrays on host or device) and ``header``."""
    state = serialization.to_state_dict(jax.device_get(tree))
    payload = serialization.msgpack_serialize(
        {"header": json.dumps(header or {}), "state": state})
    return MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload


def save(path: Path, tree, header: dict | None = None) -> int:
    """Serialise ``tree`` (arrays on host or device) with ``header``; returns bytes written."""
    data = dumps(tree, header)
    write_atomic(Path(path), data)
    return len(data)


def _read_payload(path: Path, data: bytes | None = None) -> dict:
    """The parsed payload of the checkpoint file ``path`` (or of its bytes ``data``, with
    ``path`` naming it in errors)."""
    if data is None:
        try:
            data = Path(path).read_bytes()
        except FileNotFoundError:
            raise RunFolderError(f"{path}: checkpoint not found") from None
        except OSError as e:
            raise RunFolderError(f"{path}: checkpoint cannot be read "
                                 f"({e.strerror or e})") from None
    if not data.startswith(MAGIC):
        raise CorruptFileError(f"{path}: not a qlearn checkpoint of format 1 (bad header)")
    rest = data[len(MAGIC):]
    digest, _, payload = rest.partition(b"\n")
    if hashlib.sha256(payload).hexdigest().encode() != digest:
        raise CorruptFileError(f"{path}: corrupt checkpoint (checksum mismatch: truncated "
                               f"or altered)")
    try:
        return serialization.msgpack_restore(payload)
    except Exception as e:  # a payload that passed its checksum but does not parse
        raise CorruptFileError(f"{path}: corrupt checkpoint ({type(e).__name__})") from None


def verify(path: Path, data: bytes | None = None) -> None:
    """Check a checkpoint file's (or its bytes') magic line and checksum; raises
    CorruptFileError (or RunFolderError: missing, unreadable) otherwise."""
    _read_payload(path, data)


def read_header(path: Path) -> dict:
    """The JSON header of a checkpoint (verifies the checksum)."""
    return json.loads(_read_payload(path)["header"])


def load(path: Path, template, data: bytes | None = None):
    """Restore (tree, header) with the structure of ``template``.

    ``template`` may hold arrays or ``jax.ShapeDtypeStruct`` leaves; every leaf's path,
    shape and dtype must match the file. ``data``: the file's bytes, already read (``path``
    then only names it in errors).

    Raises:
      RunFolderError: missing, corrupt, or not matching the template.
    """
    payload = _read_payload(path, data)
    state = payload["state"]
    expected = traverse_util.flatten_dict(serialization.to_state_dict(template), sep="/")
    found = traverse_util.flatten_dict(state, sep="/") if isinstance(state, dict) else {}
    for name in set(expected) - set(found) if found else ():
        if name.rsplit("/", 1)[-1] in LATER_LEAVES:
            found[name] = np.zeros(np.shape(expected[name]), expected[name].dtype)
            *parents, leaf = name.split("/")
            node = state
            for key in parents:
                node = node[key]
            node[leaf] = found[name]
    if set(expected) != set(found):
        missing = sorted(set(expected) - set(found))[:3]
        extra = sorted(set(found) - set(expected))[:3]
        raise RunFolderError(f"{path}: checkpoint does not match this run's configuration "
                             f"(missing {missing}, unexpected {extra})")
    for name, leaf in expected.items():
        if leaf is None:  # an unused optional field (e.g. DQNState.noise_key without noise)
            if found[name] is not None:
                raise RunFolderError(f"{path}: checkpoint does not match this run's "
                                     f"configuration ({name} holds a value here)")
            continue
        got = np.asarray(found[name])
        if tuple(got.shape) != tuple(np.shape(leaf)) or got.dtype != np.dtype(leaf.dtype):
            raise RunFolderError(
                f"{path}: checkpoint does not match this run's configuration ({name}: "
                f"{got.dtype}{list(got.shape)} in the file, "
                f"{np.dtype(leaf.dtype)}{list(np.shape(leaf))} expected)")
    return serialization.from_state_dict(template, state), json.loads(payload["header"])


# ----- a run folder's checkpoints/step_<N>.ckpt ----------------------------------------
def checkpoint_files(run_dir: Path) -> list[Path]:
    """The full checkpoints of a run folder, oldest first by env step (not by name)."""
    found = [(int(m.group(1)), path) for path in (Path(run_dir) / "checkpoints").glob(
        "step_*.ckpt") if (m := _STEP_FILE.search(path.name))]
    return [path for _, path in sorted(found)]


def latest_checkpoint(run_dir: Path) -> Path:
    """The newest full checkpoint of a run folder."""
    found = checkpoint_files(run_dir)
    if not found:
        raise RunFolderError(f"{run_dir}: no checkpoint to resume from")
    return found[-1]


def newest_intact(paths, read=None):
    """The first of ``paths`` (newest first) whose file passes ``read`` (default: its
    checksum), as (path, what ``read`` returned); each corrupt one skipped with a
    one-line QlearnWarning. None when none is intact."""
    read = read or (lambda path: verify(path))
    for path in paths:
        try:
            return path, read(path)
        except CorruptFileError as error:
            warnings.warn(f"{error}; falling back to the previous checkpoint", QlearnWarning,
                          stacklevel=2)
    return None


def write_run_checkpoint(out: Path, step: int, data: bytes, keep: int) -> Path:
    """Write the checkpoint file bytes ``data`` as checkpoints/step_<step>.ckpt
    (atomically) and delete all but the newest ``keep`` (by step)."""
    path = Path(out) / "checkpoints" / f"step_{step:012d}.ckpt"
    write_atomic(path, data)
    for old in checkpoint_files(out)[:-keep]:
        old.unlink()
    return path
