"""Parameter checkpoints as msgpack (flax.serialization), written atomically."""

from __future__ import annotations

from pathlib import Path

from flax import serialization

from qlearn.errors import RunFolderError
from qlearn.experiment.run_folder import write_atomic


def save(path: Path, tree) -> None:
    """Serialise a pytree of arrays to ``path`` (write aside, then rename)."""
    write_atomic(Path(path), serialization.to_bytes(tree))


def load(path: Path, template):
    """Restore a pytree shaped like ``template``; a clear RunFolderError if missing or corrupt."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RunFolderError(f"{path}: checkpoint not found") from None
    try:
        return serialization.from_bytes(template, data)
    except Exception as e:  # msgpack and shape errors come in many types
        raise RunFolderError(f"{path}: corrupt or incompatible checkpoint ({type(e).__name__})") from None
