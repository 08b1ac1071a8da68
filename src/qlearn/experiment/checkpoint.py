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
from pathlib import Path

import jax
import numpy as np
from flax import serialization, traverse_util

from qlearn.errors import CorruptFileError, RunFolderError
from qlearn.experiment.run_folder import write_atomic

MAGIC = b"QLEARN-CHECKPOINT 1\n"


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
