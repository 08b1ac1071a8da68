"""Reading a W&B offline run's file (``WANDB_DIR/wandb/offline-run-*/run-*.wandb``).

W&B's own reader for these files is internal and has moved between releases, so this
reads the format directly: a 7-byte header (``:W&B``, version), then LevelDB-log records
(crc32c u32, length u16, type u8: full 1, first 2, middle 3, last 4) in 32 KiB blocks, each
record a ``wandb_internal_pb2.Record``. Used by ``tests/test_trackers.py`` (qlearn's W&B
tracker read back) and ``pqn_minatar.py`` (purejaxql's test-during-training returns, which
their script reports only to W&B). Needs ``wandb`` installed.
"""

from __future__ import annotations

import json
from pathlib import Path

BLOCK, HEADER, RECORD_HEADER = 32768, 7, 7


def records(path: Path) -> list:
    """Every record of one ``.wandb`` file, in order."""
    from wandb.proto import wandb_internal_pb2

    data, i, found, part = Path(path).read_bytes(), HEADER, [], b""
    if data[:4] != b":W&B":
        raise ValueError(f"{path}: not a W&B run file")
    while i + RECORD_HEADER <= len(data):
        left = BLOCK - i % BLOCK
        if left < RECORD_HEADER:
            i += left
            continue
        length, kind = int.from_bytes(data[i + 4:i + 6], "little"), data[i + 6]
        if kind == 0 and length == 0:  # zero padding to the block's end
            i += left
            continue
        part += data[i + RECORD_HEADER:i + RECORD_HEADER + length]
        i += RECORD_HEADER + length
        if kind in (1, 4):
            found.append(wandb_internal_pb2.Record.FromString(part))
            part = b""
    return found


def history(wandb_dir: Path) -> tuple[set, list[dict]]:
    """(the run ids, every logged row as {key: value}) of the offline runs under
    ``wandb_dir`` (the folder that holds ``offline-run-*``), runs in name order."""
    ids, rows = set(), []
    for path in sorted(Path(wandb_dir).glob("offline-run-*/run-*.wandb")):
        for record in records(path):
            kind = record.WhichOneof("record_type")
            if kind == "run":
                ids.add(record.run.run_id)
            elif kind == "history":
                rows.append({item.key or "/".join(item.nested_key): json.loads(item.value_json)
                             for item in record.history.item})
    return ids, rows
