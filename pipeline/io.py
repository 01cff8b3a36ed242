"""Writing files whole or not at all: the one atomic writer of the project (`atomic_write`, from
`lwlspi.files`, where ``LWLSPI.save`` uses it too).

Every file the pipeline writes outside a cache entry (run folders, the run table, reports,
exported datasets) goes through `atomic_write`: a temporary file beside the target, flushed
and fsynced, given the ordinary permissions (0666 minus the umask, not mkstemp's 0600),
renamed over the target, and the folder fsynced, so a reader never sees a partial file, a
crash leaves the old file or the new one, and a failed write leaves nothing behind.
"""

from __future__ import annotations

import json
import os
from io import BytesIO
from pathlib import Path
from typing import Any

from lwlspi.files import atomic_write, fsync_dir, umask

__all__ = ["atomic_write", "fsync_dir", "hard_link", "json_safe", "umask", "write_bytes", "write_csv",
           "write_json", "write_parquet", "write_text"]


def hard_link(source: str | os.PathLike, target: str | os.PathLike) -> Path:
    """`target` as a hard link of `source` (a copy across file systems), replacing `target`
    atomically: a view of a cache file that survives the cache's deletion."""
    import shutil

    source, target = Path(source), Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(source, tmp)
    except OSError:
        shutil.copyfile(source, tmp)
    os.replace(tmp, target)
    return target


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode())


def json_safe(value: Any) -> Any:
    """NaN -> None, recursively (JSON has no NaN; a missing value reads back as null)."""
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def write_json(path: str | os.PathLike, doc: Any, *, sort_keys: bool = True, indent: int = 1) -> Path:
    """`doc` as JSON (NaN written as null; numpy values as lists), newline-terminated."""
    text = json.dumps(json_safe(doc), indent=indent, sort_keys=sort_keys, allow_nan=False,
                      default=_json_default)
    return write_text(path, text + "\n")


def _json_default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def write_parquet(path: str | os.PathLike, frame, **kwargs) -> Path:
    """A polars DataFrame as Parquet (``frame.write_parquet(buffer, **kwargs)``), made in memory
    and then written: a failed write (a full disk) is then the OSError with its errno, which
    polars' writer to a stream turns into "Invalid thrift: transport error". (The files written
    here are the pipeline's records and reports: small.)"""
    return _via_memory(path, lambda buffer: frame.write_parquet(buffer, **kwargs))


def write_csv(path: str | os.PathLike, frame) -> Path:
    """A polars DataFrame as CSV, made in memory and then written (as `write_parquet`)."""
    return _via_memory(path, frame.write_csv)


def _via_memory(path: str | os.PathLike, write) -> Path:
    """`write(buffer)` into memory, then the bytes written atomically (`write_bytes`)."""
    buffer = BytesIO()
    write(buffer)
    return write_bytes(path, buffer.getvalue())
