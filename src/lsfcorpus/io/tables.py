"""Parquet tables passed between stages, with their metadata kept in the file.

Every stage file is one Parquet table, one row per frame, plus a JSON metadata blob
stored under the schema key ``lsfcorpus`` (rate, units, labels, parameters, ...).
Marker tables are wide, pandas-friendly: ``frame, time_s, <label>_x, <label>_y,
<label>_z`` in mm, NaN where occluded.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import atomic_path

META_KEY = b"lsfcorpus"


def write_table(path: str | Path, df: pd.DataFrame, meta: dict[str, Any] | None = None) -> None:
    """Write ``df`` to ``path`` atomically, with ``meta`` as JSON in the schema metadata."""
    table = pa.Table.from_pandas(df, preserve_index=False)
    md = dict(table.schema.metadata or {})
    md.pop(
        b"pandas", None
    )  # carries library versions: would make identical content hash differently
    md[META_KEY] = json.dumps(meta or {}, sort_keys=True, default=_json_default).encode()
    table = table.replace_schema_metadata(md)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_table(path: str | Path, columns: list[str] | None = None) -> tuple[pd.DataFrame, dict]:
    """Read a stage table and its metadata; a missing or unreadable file is an InputError."""
    path = Path(path)
    try:
        table = pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise InputError(
            path, None, "file not found", "run the stage that writes it first"
        ) from None
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(
            path, None, f"not a readable Parquet file ({exc})", "delete it and run the stage again"
        ) from None
    raw = (table.schema.metadata or {}).get(META_KEY, b"{}")
    return table.to_pandas(), json.loads(raw)


def read_meta(path: str | Path) -> dict:
    """Read only the metadata blob of a stage table."""
    md = pq.read_schema(path).metadata or {}
    return json.loads(md.get(META_KEY, b"{}"))


def markers_to_frame(
    positions: np.ndarray, labels: tuple[str, ...] | list[str], rate: float
) -> pd.DataFrame:
    """Wide table ``frame, time_s, <label>_x, <label>_y, <label>_z`` from ``(f, m, 3)`` values."""
    positions = np.asarray(positions, dtype=np.float64)
    n_frames, n_markers, _ = positions.shape
    if len(labels) != n_markers:
        raise ValueError(f"got {len(labels)} labels for {n_markers} markers")
    cols = {"frame": np.arange(n_frames, dtype=np.int64), "time_s": np.arange(n_frames) / rate}
    flat = positions.reshape(n_frames, n_markers * 3)
    names = [f"{lab}_{ax}" for lab in labels for ax in "xyz"]
    df = pd.DataFrame(cols)
    return pd.concat([df, pd.DataFrame(flat, columns=names)], axis=1)


def frame_to_markers(df: pd.DataFrame, labels: list[str]) -> np.ndarray:
    """Inverse of :func:`markers_to_frame`: ``(f, m, 3)`` positions for ``labels``."""
    names = [f"{lab}_{ax}" for lab in labels for ax in "xyz"]
    missing = [n for n in names if n not in df.columns]
    if missing:
        raise InputError(
            None, "columns", f"marker columns missing: {missing[:6]}", "rerun the stage"
        )
    return df[names].to_numpy(dtype=np.float64).reshape(len(df), len(labels), 3)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
