"""A replay buffer's checkpoint kept beside the checkpoint file, written incrementally.

A 1M-frame Atari replay takes 7 GB; writing it whole at every checkpoint would cost more
than the training between two. Replay is a set of rings (one for ``qlearn.replay.uniform``,
one per env for ``qlearn.replay.frames``), and a ring is written at consecutive slots, so
the slots written since the last checkpoint are the newest ``writes - saved_writes`` of
each ring. Each checkpoint writes only those, in ``<folder>/replay/``:

* ``full_<step>.npz``: every filled slot of every ring (the first checkpoint, the first
  after a resume, and whenever the deltas since the last full file would hold as many
  slots as the buffer: about one full write per buffer's worth of new data);
* ``delta_<from>_<step>.npz``: the slots written between the checkpoints at env steps
  ``from`` and ``step``.

Each file holds, for every leaf whose leading axes are the rings' (``ring_shape``), the
flat slot indices and their values. The buffer of the checkpoint at ``step`` is the empty
buffer with the full file it names and the chain of deltas from there to ``step``
applied in order. Files no kept checkpoint needs are deleted (``index.json`` records
which full file each checkpoint uses). Files are written aside and renamed into place.

Written bytes per checkpoint: about the slots of ``checkpoint_period`` env steps (twice
that on average, with the full files), not the buffer's size.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import jax
import numpy as np
from flax import serialization, traverse_util

from qlearn.errors import RunFolderError

_FILE = re.compile(r"^(full|delta)_(?:(\d+)_)?(\d+)\.npz$")
_STEP_FILE = re.compile(r"step_(\d+)\.ckpt$")


def _row_leaves(buffer_dict: dict, ring_shape, prefix: str = "") -> dict:
    """The flattened buffer leaves under ``prefix`` whose leading axes are ``ring_shape``."""
    flat = traverse_util.flatten_dict(buffer_dict, sep="/")
    n = len(ring_shape)
    return {name: leaf for name, leaf in flat.items() if name.startswith(prefix)
            and len(np.shape(leaf)) >= n and tuple(np.shape(leaf)[:n]) == tuple(ring_shape)}


def _files(folder: Path) -> list[tuple[str, int, int, Path]]:
    """(kind, from step (-1 for full), step, path) of the replay files in ``folder``."""
    found = []
    for path in folder.glob("*.npz"):
        m = _FILE.match(path.name)
        if m:
            found.append((m.group(1), int(m.group(2)) if m.group(2) else -1, int(m.group(3)),
                          path))
    return found


class ReplayFiles:
    """The incremental replay store of one run (see the module docstring).

    Args:
      ring_shape: the buffer's leading axes that index slots: (capacity,) or
        (num_rings, slots per ring); the last is a ring's length.
      ring_key: where the slots are in the buffer's state dict: "" (the buffer itself)
        or the key of the part that holds them ("replay" of a prioritised buffer). Only
        that part's rows are written by slot; everything else (a sum tree of priorities,
        which changes anywhere) is kept whole in the checkpoint's tree.
    """

    def __init__(self, ring_shape, ring_key: str = ""):
        self.ring_shape = tuple(ring_shape)
        self.prefix = f"{ring_key}/" if ring_key else ""
        self.num_rings = int(np.prod(self.ring_shape[:-1], dtype=np.int64))
        self.ring_size = self.ring_shape[-1]
        self.saved_writes = None  # [rings] writes at the last checkpoint; None: none yet
        self.last_step = None
        self.full_step = None
        self.slots_since_full = 0
        self.restored_step = None  # files past it are a dead run's: deleted at next save
        self.bytes_written = 0  # all files written by this process (benchmarks)

    def small_leaves(self, buffer) -> dict:
        """The buffer's leaves that are not rows (positions, sizes): kept in the tree."""
        flat = traverse_util.flatten_dict(serialization.to_state_dict(buffer), sep="/")
        rows = _row_leaves(serialization.to_state_dict(buffer), self.ring_shape, self.prefix)
        return {name.replace("/", "."): leaf for name, leaf in flat.items() if name not in rows}

    def save(self, folder: Path, step: int, buffer, writes, keep: int) -> dict:
        """Write the slots of ``buffer`` written since the last save (or all of them) and
        return the tree that stands for it in the checkpoint.

        ``writes`` [rings]: slots written into each ring so far; ``keep``: checkpoints the
        driver keeps (older replay files are deleted)."""
        folder = Path(folder) / "replay"
        folder.mkdir(parents=True, exist_ok=True)
        state = serialization.to_state_dict(buffer)
        flat = traverse_util.flatten_dict(state, sep="/")
        position = np.asarray(jax.device_get(flat[self.prefix + "position"])).reshape(-1)
        size = np.asarray(jax.device_get(flat[self.prefix + "size"])).reshape(-1)
        writes = np.asarray(writes, np.int64)
        full = self.saved_writes is None
        if not full:
            new = np.minimum(writes - self.saved_writes, self.ring_size)
            full = self.slots_since_full + int(new.sum()) >= self.num_rings * self.ring_size
        count = size.astype(np.int64) if full else new
        whole = full and bool((size == self.ring_size).all())  # every slot, in order: no copy
        index = np.arange(self.num_rings * self.ring_size) if whole else np.concatenate([
            r * self.ring_size + (position[r] - count[r] + np.arange(count[r])) % self.ring_size
            for r in range(self.num_rings)]).astype(np.int64)
        arrays = {"index": index}
        for name, leaf in _row_leaves(state, self.ring_shape, self.prefix).items():
            rows = leaf.reshape((-1,) + tuple(leaf.shape[len(self.ring_shape):]))
            arrays["leaf." + name.replace("/", ".")] = np.asarray(
                jax.device_get(rows if whole else rows[index]))
        if self.restored_step is not None:  # a dead run's files past the resumed step
            for _, _, end, path in _files(folder):
                if end > self.restored_step:
                    path.unlink()
            self.restored_step = None
        name = f"full_{step:012d}.npz" if full else f"delta_{self.last_step:012d}_{step:012d}.npz"
        self._write(folder / name, arrays)
        if full:
            self.full_step, self.slots_since_full = step, 0
        else:
            self.slots_since_full += int(new.sum())
        self.saved_writes, self.last_step = writes.copy(), step
        self._forget(folder, step, keep)
        return {"full_step": np.asarray(self.full_step, np.int64),
                **{k: np.asarray(jax.device_get(v)) for k, v in self.small_leaves(buffer).items()}}

    def template(self, buffer_template) -> dict:
        """The shapes of ``save``'s tree for a buffer of ``buffer_template``'s shapes."""
        return {"full_step": jax.ShapeDtypeStruct((), np.int64),
                **self.small_leaves(buffer_template)}

    def restore(self, folder: Path, step: int, tree: dict, buffer_template, writes):
        """The buffer of the checkpoint at ``step`` (``tree``: what ``save`` returned),
        as numpy arrays shaped like ``buffer_template``; later saves continue its chain.

        Raises:
          RunFolderError: a replay file is missing or does not fit.
        """
        folder = Path(folder) / "replay"
        full_step = int(tree["full_step"])
        files = {(kind, start, end): path for kind, start, end, path in _files(folder)}
        chain, end = [], step
        while end != full_step:
            starts = [s for (kind, s, e) in files if kind == "delta" and e == end]
            if len(starts) != 1 or not full_step <= starts[0] < end:
                raise RunFolderError(f"{folder}: the replay delta ending at step {end} is "
                                     f"missing or ambiguous; cannot restore the replay")
            chain.append(files[("delta", starts[0], end)])
            end = starts[0]
        if ("full", -1, full_step) not in files:
            raise RunFolderError(f"{folder}: replay file full_{full_step:012d}.npz is missing")
        chain.append(files[("full", -1, full_step)])
        state_template = serialization.to_state_dict(buffer_template)
        flat = traverse_util.flatten_dict(state_template, sep="/")
        rows = _row_leaves(state_template, self.ring_shape, self.prefix)
        restored = {}
        for name, leaf in flat.items():
            if name in rows:
                restored[name] = np.zeros((self.num_rings * self.ring_size,)
                                          + tuple(leaf.shape[len(self.ring_shape):]),
                                          leaf.dtype)
            else:
                restored[name] = np.asarray(tree[name.replace("/", ".")], leaf.dtype)
        slots = 0
        for path in reversed(chain):
            with np.load(path) as data:
                index = data["index"]
                slots += len(index) if path.name.startswith("delta") else 0
                for name in rows:
                    values = data["leaf." + name.replace("/", ".")]
                    if values.shape[1:] != restored[name].shape[1:]:
                        raise RunFolderError(f"{path}: replay rows of {name} do not fit "
                                             f"this run's buffer")
                    restored[name][index] = values
        for name in rows:
            restored[name] = restored[name].reshape(tuple(flat[name].shape))
        self.saved_writes = np.asarray(writes, np.int64).copy()
        self.last_step, self.full_step, self.slots_since_full = step, full_step, slots
        self.restored_step = step
        return serialization.from_state_dict(buffer_template,
                                             traverse_util.unflatten_dict(restored, sep="/"))

    def mark_dirty(self, slots_per_ring: int) -> None:
        """The newest ``slots_per_ring`` slots of every ring changed in place (a cut):
        the next save writes them again."""
        if self.saved_writes is not None:
            self.saved_writes = self.saved_writes - slots_per_ring

    def _write(self, path: Path, arrays: dict) -> None:
        temporary = path.with_name(path.name + ".tmp")
        with open(temporary, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, path)
        self.bytes_written += path.stat().st_size

    def _forget(self, folder: Path, step: int, keep: int) -> None:
        """Record which full file the checkpoint at ``step`` uses, and delete the files
        that none of the ``keep`` newest checkpoints (this one included: the driver
        deletes the older ones once it is written) needs."""
        index_path = folder / "index.json"
        try:
            uses = {int(k): v for k, v in json.loads(index_path.read_text()).items()}
        except (FileNotFoundError, ValueError):
            uses = {}
        uses[step] = self.full_step
        present = sorted({int(m.group(1)) for p in folder.parent.glob("step_*.ckpt")
                          if (m := _STEP_FILE.search(p.name))} | {step})[-keep:]
        uses = {s: uses[s] for s in present if s in uses}
        if len(uses) == len(present):  # every checkpoint still present is known
            oldest = min(uses.values())
            for kind, _, end, path in _files(folder):
                if end < oldest or (kind == "delta" and end == oldest):
                    path.unlink()
        temporary = index_path.with_name("index.json.tmp")
        temporary.write_text(json.dumps(uses))
        os.replace(temporary, index_path)
