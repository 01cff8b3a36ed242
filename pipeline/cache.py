"""A content-addressed cache of stage outputs, safe against kills, races and bit rot.

An entry is a folder ``<cache>/<stage>/<key>/`` holding the stage's files and a
``manifest.json`` that records the sha256 and size of each file. The key is the sha256 of
a canonical JSON document: the stage's own resolved parameters, the keys of its inputs and
its code version (see `code_version`). Nothing else can change a stage's output.

The rules, and how they are kept:

- *Atomic.* A stage writes into a fresh temporary folder ``<stage>/.tmp/<key>.<pid>.<rand>``;
  the manifest is written last, then the folder is renamed to its final name. A stage killed
  midway leaves only a temporary folder, which is never read and is removed by the next
  writer of that key.
- *Trusted only when whole.* An entry is used only when its manifest parses and every file
  it lists has the recorded size and sha256. Anything else (a missing manifest, a truncated
  file, a flipped byte) is moved aside and recomputed.
- *Concurrent jobs.* The writer of a key holds an exclusive ``fcntl.flock`` on
  ``<stage>/.locks/<key>.lock``. A second job needing the same key waits for the lock, then
  finds the entry complete and uses it: both get the same bytes, computed once.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import math
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from importlib import metadata as _metadata
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"
_HASH_CHUNK = 1 << 20

# For tests of a killed stage: when this variable names a stage, its writer pauses after the
# files are written (before the manifest and the rename) so a test can kill it there.
_PAUSE_ENV = "LWLSPI_CACHE_PAUSE_STAGE"


class CacheError(RuntimeError):
    """A stage did not write the files it declared."""


# ---------------------------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------------------------


def canonical(value: Any) -> Any:
    """Plain JSON values with a fixed form: sorted mappings, floats as repr, no NaN ambiguity."""
    if isinstance(value, Mapping):
        return {str(k): canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(float(value))  # repr round-trips, so 0.1 and 0.1000000000000001 differ
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return canonical(value.tolist())
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot hash a value of type {type(value).__name__}: {value!r}")


def digest(document: Any) -> str:
    """sha256 (hex) of the canonical JSON of `document`."""
    text = json.dumps(canonical(document), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def package_version() -> str:
    try:
        return _metadata.version("lwlspi")
    except _metadata.PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "0+unknown"


_SOURCE_DIGESTS: dict[str, str] = {}


def source_digest(modules: Iterable[str]) -> str:
    """sha256 of the source files of the given packages or modules (e.g. "lwlspi", "sims").

    Part of a stage's code version, so an edit of the algorithm or a simulator invalidates
    the entries it produced, even between releases.
    """
    import importlib.util

    h = hashlib.sha256()
    for name in sorted(modules):
        if name not in _SOURCE_DIGESTS:
            spec = importlib.util.find_spec(name)
            if spec is None or spec.origin is None:
                _SOURCE_DIGESTS[name] = "missing"
            else:
                origin = Path(spec.origin)
                files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
                m = hashlib.sha256()
                for f in files:
                    m.update(f.relative_to(origin.parent).as_posix().encode())
                    m.update(f.read_bytes())
                _SOURCE_DIGESTS[name] = m.hexdigest()
        h.update(f"{name}:{_SOURCE_DIGESTS[name]};".encode())
    return h.hexdigest()


def code_version(stage_version: int, modules: Iterable[str]) -> dict[str, Any]:
    """The code version of a stage: its own CODE_VERSION, the package version, the sources."""
    return {"stage": int(stage_version), "package": package_version(),
            "sources": source_digest(modules)}


# ---------------------------------------------------------------------------------------------
# Entries
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Entry:
    """A trusted cache entry: its folder, its key and whether this call computed it."""

    stage: str
    key: str
    path: Path
    computed: bool

    def file(self, name: str) -> Path:
        return self.path / name


def _read_manifest(path: Path) -> dict | None:
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        return None
    return manifest


def verify(path: Path, key: str | None = None) -> bool:
    """True when the folder is a whole entry: manifest present, every file's size and sha256 match."""
    manifest = _read_manifest(path)
    if manifest is None or (key is not None and manifest.get("key") != key):
        return False
    for name, rec in manifest["files"].items():
        f = path / name
        try:
            if f.stat().st_size != rec["size"] or file_sha256(f) != rec["sha256"]:
                return False
        except (OSError, KeyError, TypeError):
            return False
    return True


@contextlib.contextmanager
def file_lock(path: Path):
    """An exclusive fcntl lock on `path` (created if needed), released on exit or process death."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class Cache:
    """The stage cache rooted at one folder (``paths.cache``)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def entry_path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def lookup(self, stage: str, key: str) -> Entry | None:
        """The entry if it is present and whole, else None (nothing is written)."""
        path = self.entry_path(stage, key)
        if path.is_dir() and verify(path, key):
            return Entry(stage, key, path, computed=False)
        return None

    def get_or_compute(self, stage: str, key: str, compute: Callable[[Path], Iterable[str] | None],
                       meta: Mapping[str, Any] | None = None) -> Entry:
        """The trusted entry of (stage, key), computing it with ``compute(tmp_dir)`` if needed.

        compute : writes the stage's files into the empty folder it is given and returns
            their names (or None: every file in the folder). It must depend only on its
            declared inputs, so that whoever computes a key writes the same bytes.
        meta : small JSON document kept in the manifest (e.g. the key's inputs), for people.
        """
        hit = self.lookup(stage, key)
        if hit is not None:
            return hit
        stage_dir = self.root / stage
        with file_lock(stage_dir / ".locks" / f"{key}.lock"):
            hit = self.lookup(stage, key)  # another job may have finished it while we waited
            if hit is not None:
                return hit
            final = self.entry_path(stage, key)
            tmp_root = stage_dir / ".tmp"
            tmp_root.mkdir(parents=True, exist_ok=True)
            for stale in tmp_root.glob(f"{key}.*"):  # left by a killed writer of this key
                shutil.rmtree(stale, ignore_errors=True)
            if final.exists():  # present but not whole: corrupt or truncated
                aside = tmp_root / f"{key}.bad.{uuid.uuid4().hex[:8]}"
                os.rename(final, aside)
                shutil.rmtree(aside, ignore_errors=True)
            tmp = tmp_root / f"{key}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
            tmp.mkdir()
            try:
                names = compute(tmp)
                names = sorted(p.name for p in tmp.iterdir()) if names is None else sorted(names)
                files = {}
                for name in names:
                    f = tmp / name
                    if not f.is_file():
                        raise CacheError(f"stage {stage!r} did not write its declared file {name!r}")
                    files[name] = {"sha256": file_sha256(f), "size": f.stat().st_size}
                if os.environ.get(_PAUSE_ENV) == stage:  # test hook: be killed here
                    (self.root / f".paused-{stage}").write_text(str(os.getpid()))
                    time.sleep(600)
                manifest = {"stage": stage, "key": key, "files": files, "meta": canonical(meta or {})}
                with open(tmp / MANIFEST, "w") as f:
                    json.dump(manifest, f, sort_keys=True, indent=1)
                    f.flush()
                    os.fsync(f.fileno())
                os.rename(tmp, final)
                _fsync_dir(final.parent)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        return Entry(stage, key, final, computed=True)
