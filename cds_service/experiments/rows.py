"""Results as data: one row per trial in a Parquet file, written so that a kill never leaves it broken.

``cds sweep`` and ``cds demo`` write their trials here; ``cds sweep report`` and the
demo's ``results.json`` read them back.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import CDSError

__all__ = ["read_rows", "write_rows"]


def _flat(row: dict) -> dict:
    """A row with nested values as JSON text (Parquet columns of one type each).

    A list of numbers (gaps as None) stays a list column; anything else nested is JSON.
    """
    out: dict[str, object] = {}
    for k, v in row.items():
        if k == "log":
            continue
        if isinstance(v, dict) or (
            isinstance(v, list | tuple) and not all(x is None or isinstance(x, int | float) for x in v)
        ):
            out[k] = json.dumps(v, sort_keys=True)
        elif isinstance(v, tuple):
            out[k] = list(v)
        elif isinstance(v, np.generic):
            out[k] = v.item()
        else:
            out[k] = v
    return out


def write_rows(path, rows: list[dict]) -> None:
    """Write every row to ``path`` (Parquet), atomically: a temporary file, then a rename."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = [_flat(r) for r in rows]
    columns = list(dict.fromkeys(k for r in flat for k in r))
    table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in flat])
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_rows(path) -> list[dict]:
    """The rows of a results file (an empty list when there is none)."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        return []
    try:
        return pq.read_table(path).to_pylist()
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        raise CDSError(f"{path}: not a readable results file ({type(exc).__name__}: {exc})") from None
