"""A content-addressed cache of stage outputs, safe against kills, races and bit rot.

An entry is a folder ``<cache>/<stage>/<key>/`` holding the stage's files and a
``manifest.json`` that records the sha256 and size of each file. The key is the sha256 of
a canonical JSON document: the stage's own resolved parameters, the keys of its inputs and
its code version (see `code_version`). Nothing else can change a stage's output. The first
writer also leaves a marker file ``<cache>/.stage-cache``, so that `du`, `profile` and `prune`
know a cache from any other folder (a cache written before the marker is known by its entries).

The rules, and how they are kept:

- *Atomic.* A stage writes into a fresh temporary folder ``<stage>/.tmp/<key>.<pid>.<rand>``;
  the manifest is written last, then the folder is renamed to its final name. A stage killed
  midway leaves only a temporary folder, which is never read and is removed by the next
  writer of that key, or by `prune` (whenever no writer of that key is at work).
- *Trusted only when whole.* An entry is used only when its manifest parses and every file
  it lists has the recorded size and sha256. Anything else (a missing manifest, a truncated
  file, a flipped byte) is moved aside and recomputed.
- *Concurrent jobs.* The writer of a key holds an exclusive ``fcntl.flock`` on
  ``<stage>/.locks/<key>.lock``. A second job needing the same key waits for the lock, then
  finds the entry complete and uses it: both get the same bytes, computed once.
- *Pinned while used.* A process registers every entry it looks up or writes in its own file
  ``<cache>/.readers/<host>.<pid>.<rand>`` (one ``stage/key`` line each), which it holds
  ``flock``-ed for as long as a `Cache` or an `Entry` of that cache lives in it (the kernel
  drops the lock when the process dies). It registers an entry while it holds the entry's
  lock shared and has just verified it; `prune` removes an entry only while it holds the
  entry's lock exclusive (taken without waiting: a writer at work means "in use") and no live
  registration names it. So an entry a running job is using never disappears under it, and
  an entry removed before a job looks it up is simply missing there: recomputed.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import logging
import math
import os
import shutil
import socket
import threading
import time
import uuid
import weakref
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from importlib import metadata as _metadata
from pathlib import Path
from typing import Any

from pipeline.io import fsync_dir

MANIFEST = "manifest.json"
MARKER = ".stage-cache"  # <cache>/.stage-cache: "this folder is a stage cache" (see check_cache)
_MARKER_TEXT = ("A stage cache of the LWLSPI pipeline (pipeline/cache.py): <stage>/<key>/ entries.\n"
                "Bound it with `python -m pipeline.cache prune`, or delete the folder to start afresh.\n")
READERS = ".readers"  # <cache>/.readers/<host>.<pid>.<rand>: the entries a live process uses

# For tests of a killed stage: when this variable names a stage, its writer pauses after the
# files are written (before the manifest and the rename) so a test can kill it there.
_PAUSE_ENV = "LWLSPI_CACHE_PAUSE_STAGE"


class CacheError(RuntimeError):
    """A stage did not write the files it declared."""


class NotACacheError(ValueError):
    """A folder given as a stage cache is not one (see `check_cache`); nothing in it was touched."""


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
    """sha256 (hex) of a file's bytes (hashlib.file_digest: read into one buffer, the GIL released
    while hashing, so lookups on two threads hash two files at once)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@functools.cache
def package_version() -> str:
    """The installed lwlspi version, read once per process (a key of every stage: importlib's
    metadata lookup scans the installed distributions at each call)."""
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


_KERNELS: list[str] = []


def kernels() -> str:
    """The numerical kernels of this process (pipeline.kernels.path_id, read once): results
    computed under other kernels differ in the last bits, so they get other keys."""
    if not _KERNELS:
        from pipeline.kernels import path_id

        _KERNELS.append(path_id())
    return _KERNELS[0]


def code_version(stage_version: int, modules: Iterable[str]) -> dict[str, Any]:
    """The code version of a stage: its own version, the package version, the digest of the
    sources it runs, and the numerical kernels (pipeline.kernels) it runs on."""
    return {"stage": int(stage_version), "package": package_version(),
            "sources": source_digest(modules), "kernels": kernels()}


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
    # this process's registration of the entry (see _Pins): prune keeps it while the Entry lives
    pins: Any = field(default=None, compare=False, repr=False)

    def file(self, name: str) -> Path:
        """The path of one of the entry's files; KeyError if the stage did not write it."""
        if name not in self.files():
            raise KeyError(f"cache entry {self.stage}/{self.key[:12]} has no file {name!r}; "
                           f"it has {', '.join(self.files()) or 'none'}")
        return self.path / name

    def has(self, name: str) -> bool:
        return name in self.files()

    def files(self) -> list[str]:
        """The names of the files the stage wrote (from the manifest)."""
        manifest = _read_manifest(self.path)
        return sorted(manifest["files"]) if manifest else []


def _read_manifest(path: Path) -> dict | None:
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict) or not manifest["files"]:
        return None  # every stage writes at least one file: an empty list is a damaged manifest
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


def _remove(path: Path) -> None:
    """Remove a leftover folder or file (best effort)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            path.unlink()


def lock_path(stage_dir: Path, key: str) -> Path:
    """The lock file of an entry: ``<stage>/.locks/<key>.lock`` (writers, readers and prune)."""
    return stage_dir / ".locks" / f"{key}.lock"


@contextlib.contextmanager
def file_lock(path: Path, shared: bool = False):
    """An exclusive (or `shared`) fcntl lock on `path` (created if needed), released on exit or
    process death."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def _shared_lock(path: Path):
    """A shared `file_lock` on an entry's lock file while it is verified and registered (waits
    for a writer or a prune of that key). Where the lock file cannot be opened (a read-only
    cache, a damaged .locks) nothing can write or prune the entry either: no lock."""
    with contextlib.ExitStack() as held:
        with contextlib.suppress(OSError):  # (taking the lock only: the caller's errors pass)
            held.enter_context(file_lock(path, shared=True))
        yield


class _Pins:
    """The entries of one cache that this process uses, registered in its own file
    ``<cache>/.readers/<host>.<pid>.<rand>`` (one ``stage/key`` line each), which it holds
    flock-ed exclusive until this object is garbage (every `Cache` and `Entry` of the cache in
    this process gone) or the process dies. `prune` spares every entry a locked file names."""

    def __init__(self, root: Path):
        self.root = root
        self.path: Path | None = None
        self._file = None
        self._pid = None
        self._keys: set[tuple[str, str]] = set()
        self._mutex = threading.Lock()

    def add(self, stage: str, key: str) -> None:
        """Register an entry (call with its lock held, after verifying it). On a cache where the
        file cannot be written (read-only) nothing is registered: nothing can prune it either."""
        with self._mutex:
            if self._pid != os.getpid():  # first use, or a forked child: a file of its own
                self._file, self._pid, self._keys = None, os.getpid(), set()
            if (stage, key) in self._keys:
                return
            try:
                if self._file is None:
                    folder = self.root / READERS
                    folder.mkdir(exist_ok=True)
                    path = folder / f"{socket.gethostname()}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
                    f = open(path, "a")  # prune leaves an unlocked file younger than a minute
                    fcntl.flock(f.fileno(), fcntl.LOCK_EX)
                    self._file, self.path = f, path
                self._file.write(f"{stage}/{key}\n")
                self._file.flush()
                self._keys.add((stage, key))
            except OSError:
                pass

    def close(self) -> None:
        with contextlib.suppress(Exception):
            if self._file is not None and self._pid == os.getpid():
                self.path.unlink(missing_ok=True)
                self._file.close()
            self._file = None

    __del__ = close

    def __reduce__(self):  # a registration does not travel to another process
        return (_no_pins, ())


def _no_pins() -> None:
    return None


_PINS: weakref.WeakValueDictionary[str, _Pins] = weakref.WeakValueDictionary()
_PINS_MUTEX = threading.Lock()


def _pins_for(root: Path) -> _Pins:
    with _PINS_MUTEX:
        name = os.path.realpath(root)
        pins = _PINS.get(name)
        if pins is None:
            pins = _PINS[name] = _Pins(Path(name))
        return pins


class Cache:
    """The stage cache rooted at one folder (``paths.cache``)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self._pins = _pins_for(self.root)
        # entries verified in this process, with the (name, size, mtime) of their files: a
        # later lookup re-hashes only an entry whose files changed on disk since
        self._trusted: dict[tuple[str, str], tuple[Entry, tuple]] = {}
        self._marked = False

    def _mark(self) -> None:
        """Leave the cache's marker file (`MARKER`) before the first write of this Cache, so that
        `check_cache` knows the folder even while it holds no entry yet (a first writer killed
        midway). Best effort: where it cannot be written, nothing else can be either."""
        if self._marked:
            return
        with contextlib.suppress(OSError):
            self.root.mkdir(parents=True, exist_ok=True)
            with open(self.root / MARKER, "x") as f:
                f.write(_MARKER_TEXT)
        self._marked = True

    @staticmethod
    def _stats(path: Path) -> tuple | None:
        manifest = _read_manifest(path)
        if manifest is None:
            return None
        try:
            return tuple((name, (path / name).stat().st_size, (path / name).stat().st_mtime_ns)
                         for name in sorted(manifest["files"]))
        except OSError:
            return None

    def _touch(self, path: Path) -> None:
        """Mark an entry as used now (its folder's mtime), for `prune`."""
        with contextlib.suppress(OSError):
            os.utime(path)

    def _folder(self, path: Path) -> Path:
        """`path`, a folder of the cache's own (a stage's folder, its .locks or .tmp), created if
        needed. Anything else standing there or above it inside the cache (a file, a dangling
        link) holds no entry: it is removed, with a warning, and the folder made."""
        try:
            path.mkdir(parents=True, exist_ok=True)
            return path
        except (FileExistsError, NotADirectoryError):
            pass
        probe = self.root
        for part in path.relative_to(self.root).parts:
            probe = probe / part
            if not probe.is_dir() and (probe.exists() or probe.is_symlink()):
                logging.getLogger("pipeline").warning(
                    f"cache: {probe} was a file, not a folder (a damaged cache); replaced by a folder")
                probe.unlink(missing_ok=True)
        path.mkdir(parents=True, exist_ok=True)
        return path

    def entry_path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def lookup(self, stage: str, key: str) -> Entry | None:
        """The entry if it is present and whole, else None. Nothing is written but, for an entry
        found, its lock file and this process's registration of it (`prune` then keeps it)."""
        path = self.entry_path(stage, key)
        known = self._trusted.get((stage, key))
        if known is not None and known[1] == self._stats(path):
            return known[0]
        if not path.is_dir():
            self._trusted.pop((stage, key), None)
            return None
        with _shared_lock(lock_path(self.root / stage, key)):  # no prune between verify and register
            return self._lookup_locked(stage, key)

    def _lookup_locked(self, stage: str, key: str) -> Entry | None:
        """`lookup` with the key's lock held (shared or exclusive) by the caller."""
        path = self.entry_path(stage, key)
        if path.is_dir() and verify(path, key):
            self._pins.add(stage, key)
            self._touch(path)
            entry = Entry(stage, key, path, computed=False, pins=self._pins)
            self._trusted[(stage, key)] = (entry, self._stats(path))
            return entry
        self._trusted.pop((stage, key), None)
        return None

    def get_or_compute(self, stage: str, key: str, compute: Callable[[Path], Iterable[str] | None],
                       meta: Mapping[str, Any] | None = None,
                       spent_before: Mapping[str, float] | None = None) -> Entry:
        """The trusted entry of (stage, key), computing it with ``compute(tmp_dir)`` if needed.

        compute : writes the stage's files into the empty folder it is given and returns
            their names (or None: every file in the folder). It must depend only on its
            declared inputs, so that whoever computes a key writes the same bytes.
        meta : small JSON document kept in the manifest (e.g. the key's inputs), for people.
        spent_before : {"cpu_s", "wall_s"} of work done for this entry before ``compute`` (its
            share of a batch computed with others: ``pipeline.graph``), added to its profile.
        """
        hit = self.lookup(stage, key)
        if hit is not None:
            return hit
        stage_dir = self.root / stage
        lock = lock_path(stage_dir, key)
        self._mark()
        self._folder(lock.parent)
        if lock.is_dir() and not lock.is_symlink():  # a folder where the lock file goes: damage
            logging.getLogger("pipeline").warning(f"cache: {lock} was a folder, not a lock file; removed")
            _remove(lock)
        with file_lock(lock):
            hit = self._lookup_locked(stage, key)  # another job may have finished it while we waited
            if hit is not None:
                return hit
            final = self.entry_path(stage, key)
            tmp_root = self._folder(stage_dir / ".tmp")
            for stale in tmp_root.glob(f"{key}.*"):  # left by a killed writer of this key
                _remove(stale)
            if final.exists() or final.is_symlink():  # present but not whole: corrupt or truncated
                aside = tmp_root / f"{key}.bad.{uuid.uuid4().hex[:8]}"
                os.rename(final, aside)
                _remove(aside)
            tmp = tmp_root / f"{key}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
            tmp.mkdir()
            try:
                cpu0, wall0 = time.process_time(), time.perf_counter()
                names = compute(tmp)
                before = spent_before or {}
                spent = {"cpu_s": round(time.process_time() - cpu0 + before.get("cpu_s", 0.0), 4),
                         "wall_s": round(time.perf_counter() - wall0 + before.get("wall_s", 0.0), 4)}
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
                fsync_dir(final.parent)
                self._pins.add(stage, key)
                # what computing it cost, beside the entry (for `profile`; an entry's own bytes
                # do not depend on who computed it, or how fast)
                with contextlib.suppress(OSError):
                    (stage_dir / ".profile").mkdir(exist_ok=True)
                    (stage_dir / ".profile" / f"{key}.json").write_text(json.dumps(spent))
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        self._trusted[(stage, key)] = (Entry(stage, key, final, computed=False, pins=self._pins),
                                       self._stats(final))
        return Entry(stage, key, final, computed=True, pins=self._pins)


# ---------------------------------------------------------------------------------------------
# Size and pruning (python -m pipeline.cache du | prune)
# ---------------------------------------------------------------------------------------------

# A launcher's plan folder (.graph/<time>: its waves' plans and logs) goes only when nothing in
# it changed for this many days (or --older-than, if more): nothing tells whether the run that
# owns it is still waiting on a wave, and its workers read the plan from there.
GRAPH_SAFE_DAYS = 7.0
# An unlocked registration file younger than this may be one being created (it is locked right
# after): kept. Older unlocked ones were left by dead processes: removed.
_READER_GRACE_S = 60.0
_PRUNE_BATCH = 256  # entries locked at once by prune


class PruneError(OSError):
    """prune could not remove something (a read-only cache, another user's files). `removed`
    lists what it removed before; an entry goes by one rename, so none is left half-deleted."""

    removed: list[Path]


def _listdir(folder: Path) -> list[Path]:
    try:
        return sorted(folder.iterdir())
    except OSError:  # missing, a file, vanished meanwhile
        return []


def _is_entry(entry: Path) -> bool:
    """True when the folder is an entry of this cache by its manifest: one that parses, lists
    files, and names this stage and this key (its folder's parent and its own name). Its files
    are not hashed (see `verify`). Anything else under a stage folder is no entry of ours."""
    manifest = _read_manifest(entry)
    return (manifest is not None and manifest.get("key") == entry.name
            and manifest.get("stage") == entry.parent.name)


def _entries(root: Path):
    """(stage, entry folder) of every whole-looking entry (a folder with a manifest of this
    cache, see `_is_entry`): the only folders du, profile and prune count or remove."""
    for stage_dir in (p for p in _listdir(root) if p.is_dir() and not p.name.startswith(".")):
        for entry in (p for p in _listdir(stage_dir) if p.is_dir() and not p.name.startswith(".")):
            if _is_entry(entry):
                yield stage_dir.name, entry


def _is_key_lock(path: Path) -> bool:
    """A writer's lock file ``<key>.lock`` of a 64-hex-digit key (sha256, as `digest` gives)."""
    key = path.name.removesuffix(".lock")
    return path.name.endswith(".lock") and len(key) == 64 and all(c in "0123456789abcdef" for c in key)


def check_cache(root: str | os.PathLike) -> None:
    """Raise NotACacheError unless `root` is a stage cache, or may become one: missing or empty
    (nothing written yet), or holding the marker (`MARKER`), an entry (`_is_entry`), or a writer's
    lock file ``<stage>/.locks/<key>.lock`` (a cache written before the marker, its entries all
    pruned or its writers killed). So prune never removes anything from a folder that is not a
    cache (a run's outputs, /etc), and du and profile do not report its folders as stages."""
    root = Path(root)
    children = _listdir(root)
    if not children or (root / MARKER).is_file():
        return
    stage_dirs = [p for p in children if p.is_dir() and not p.name.startswith(".")]
    for stage_dir in stage_dirs:
        if any(_is_key_lock(p) for p in _listdir(stage_dir / ".locks")):
            return
    if next(_entries(root), None) is not None:
        return
    names = [p.name for p in children]
    held = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
    raise NotACacheError(
        f"{root} is not a stage cache (no {MARKER} marker, no <stage>/<key>/{MANIFEST} entry; it holds {held}): "
        f"fix the path: give the cache folder of a pipeline run (its paths.cache, default <paths.out>/.cache); "
        f"nothing was touched")


def _mtime(path: Path) -> float | None:
    try:
        return path.stat().st_mtime
    except OSError:
        return None


def _size(path: Path) -> int:
    total = 0
    for f in path.rglob("*"):
        with contextlib.suppress(OSError):  # removed meanwhile (a writer replacing a bad entry)
            if f.is_file():
                total += f.stat().st_size
    return total


def _newest(path: Path) -> float | None:
    """The latest mtime of a folder and of everything in it."""
    times = [t for t in (_mtime(p) for p in [path, *path.rglob("*")]) if t is not None]
    return max(times, default=None)


def usage(root: str | os.PathLike) -> dict[str, dict[str, int]]:
    """Per stage: entries, bytes, and the age in days of its least recently used entry."""
    out: dict[str, dict[str, int]] = {}
    now = time.time()
    for stage, entry in _entries(Path(root)):
        mtime = _mtime(entry)
        if mtime is None:  # removed meanwhile
            continue
        row = out.setdefault(stage, {"entries": 0, "bytes": 0, "oldest_days": 0})
        row["entries"] += 1
        row["bytes"] += _size(entry)
        row["oldest_days"] = max(row["oldest_days"], int((now - mtime) // 86400))
    return out


def _try_lock(held: contextlib.ExitStack, path: Path, dry_run: bool) -> bool:
    """Take the exclusive lock `path` without waiting, kept until `held` closes. False when
    someone holds it: a writer of that key at work, or a job verifying the entry to use it."""
    fd = None
    try:
        path.parent.mkdir(exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        with contextlib.suppress(OSError):  # a read-only cache: an existing lock file still locks
            fd = os.open(path, os.O_RDONLY)
        if fd is None:
            if dry_run:  # no lock file and none can be made: no writer can hold it either
                return True
            raise e
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return False
    except OSError:
        os.close(fd)
        raise
    held.callback(os.close, fd)
    return True


def _pinned(root: Path, stale: list[Path] | None = None) -> set[tuple[str, str]]:
    """(stage, key) of every entry a live process has registered (see _Pins); the registration
    files of dead processes (unlocked, older than a minute) go to `stale`."""
    pinned: set[tuple[str, str]] = set()
    for path in _listdir(root / READERS):
        try:
            f = open(path)
        except OSError:
            continue
        with f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            except OSError:  # locked by its (live) process; or unknown: count it as live
                for line in f.read().splitlines():
                    stage, _, key = line.partition("/")
                    pinned.add((stage, key))
                continue
            age = time.time() - (_mtime(path) or time.time())
            if stale is not None and age > _READER_GRACE_S:
                stale.append(path)
    return pinned


def _set_aside(entry: Path) -> Path | None:
    """Move an entry out of its place in one rename (into its stage's .tmp), and drop its
    profile record; the moved folder (or None if the entry was gone already)."""
    tmp_root = entry.parent / ".tmp"
    tmp_root.mkdir(exist_ok=True)
    aside = tmp_root / f"{entry.name}.pruned.{uuid.uuid4().hex[:8]}"
    try:
        os.rename(entry, aside)
    except FileNotFoundError:  # another prune, or a writer replacing a bad entry, was first
        return None
    (entry.parent / ".profile" / f"{entry.name}.json").unlink(missing_ok=True)
    return aside


def _rmtree(path: Path) -> None:
    """Remove a leftover folder (or file); OSError if it cannot be (not if it is gone)."""
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass


def prune(root: str | os.PathLike, older_than_days: float | None = None,
          max_bytes: int | None = None, dry_run: bool = False,
          in_use: list[Path] | None = None) -> list[Path]:
    """Remove entries not used for `older_than_days`, then the least recently used ones until the
    cache holds at most `max_bytes`; also leftovers of killed writers and old plan folders.
    Returns the removed folders (with `dry_run`: those it would remove, nothing is touched).

    "Used" = looked up or written (each use sets the entry folder's mtime). Removing an entry
    is safe: the next run that needs it computes it again, with the same bytes. It never
    breaks a running job:

    - an entry is removed only while prune holds its lock (``<stage>/.locks/<key>.lock``),
      taken without waiting; a writer of that key at work or a job verifying it holds that
      lock, so the entry is skipped (appended to `in_use`) instead;
    - and only when no live process has registered it in ``<cache>/.readers/`` (every process
      registers, under that lock, each entry it looks up or writes, and keeps the registration
      while it holds a `Cache` or an `Entry` of that cache): skipped too, into `in_use`.
      Skipped entries still count towards `max_bytes`: the next older ones go in their place;
    - an entry goes by one rename out of its place (then its files are deleted), so a job
      finds it whole or missing, never half-deleted; missing, it is recomputed;
    - a writer's temporary folder ``<stage>/.tmp/<key>.*`` is removed, whatever its age, when
      the key's lock is free: a live writer holds it from creating that folder until it
      renames it into place, so a free lock means the folder was left by a killed writer;
    - a launcher's plan folder ``.graph/<time>`` goes only when nothing in it changed for
      `older_than_days` and at least GRAPH_SAFE_DAYS (7 days): a run may still be waiting
      on its wave;
    - registration files of dead processes (unlocked, older than a minute) are removed.

    Raises NotACacheError, before touching anything, when `root` is not a stage cache (see
    `check_cache`); PruneError (an OSError) when something cannot be removed, e.g. on a read-only
    cache; its `removed` lists what went before.
    """
    root = Path(root)
    removed: list[Path] = []
    in_use = [] if in_use is None else in_use
    if not root.is_dir():
        return removed
    check_cache(root)
    now = time.time()
    entries = sorted(((m, stage, e) for stage, e in _entries(root) if (m := _mtime(e)) is not None),
                     key=lambda t: t[0])
    sizes = {e: _size(e) for _, _, e in entries} if max_bytes is not None else {}
    total = sum(sizes.values())

    def wanted(mtime: float) -> bool:
        return ((older_than_days is not None and now - mtime > older_than_days * 86400)
                or (max_bytes is not None and total > max_bytes))

    stale: list[Path] = []
    try:
        for start in range(0, len(entries), _PRUNE_BATCH):
            batch = entries[start:start + _PRUNE_BATCH]
            if not wanted(batch[0][0]):  # oldest first, and the total only shrinks: done
                break
            asides = []
            with contextlib.ExitStack() as held:
                free = [_try_lock(held, lock_path(root / stage, e.name), dry_run)
                        for _, stage, e in batch]
                pinned = _pinned(root, stale)  # read with the locks held: a registration needs one
                for (mtime, stage, e), is_free in zip(batch, free, strict=True):
                    if not wanted(mtime):
                        break
                    if not is_free or (stage, e.name) in pinned:
                        in_use.append(e)
                        continue
                    if not dry_run:
                        aside = _set_aside(e)
                        if aside is None:
                            continue
                        asides.append(aside)
                    removed.append(e)
                    total -= sizes.get(e, 0)
            for aside in asides:  # out of place already: deleted without holding the locks
                shutil.rmtree(aside, ignore_errors=True)
        for stage_dir in (p for p in _listdir(root) if p.is_dir() and not p.name.startswith(".")):
            by_key: dict[str, list[Path]] = {}
            for t in _listdir(stage_dir / ".tmp"):
                by_key.setdefault(t.name.split(".")[0], []).append(t)
            for key, leftovers in by_key.items():
                with contextlib.ExitStack() as held:
                    if not _try_lock(held, lock_path(stage_dir, key), dry_run):
                        continue  # a writer of that key is at work: its folder is live
                    for t in leftovers:
                        if not dry_run:
                            _rmtree(t)
                        removed.append(t)
        graph_days = max(older_than_days if older_than_days is not None else 0.0, GRAPH_SAFE_DAYS)
        for g in _listdir(root / ".graph"):
            newest = _newest(g)
            if newest is not None and now - newest > graph_days * 86400:
                if not dry_run:
                    _rmtree(g)
                removed.append(g)
    except OSError as e:
        err = PruneError(e.errno, e.strerror, e.filename)
        err.removed = removed
        raise err from e
    if not dry_run:
        for path in stale:
            with contextlib.suppress(OSError):
                path.unlink()
    return removed


def _read_profile(path: Path) -> dict[str, float]:
    """A profile record {"cpu_s": s, "wall_s": s}; {} when it is missing, not JSON, or not of
    that shape (a list, a string where a number goes, a negative or non-finite number)."""
    try:
        spent = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(spent, dict):
        return {}
    out = {}
    for name in ("cpu_s", "wall_s"):
        value = spent.get(name, 0.0)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or value < 0:
            return {}
        out[name] = float(value)
    return out


def profile(root: str | os.PathLike) -> dict[str, dict[str, float]]:
    """Per stage: entries, and the CPU and wall seconds their computation took (sum, mean, max),
    from ``<stage>/.profile/<key>.json`` (written beside each entry by its writer; a missing or
    unreadable record counts as 0 s)."""
    out: dict[str, dict[str, float]] = {}
    for stage, entry in _entries(Path(root)):
        spent = _read_profile(entry.parent / ".profile" / f"{entry.name}.json")
        row = out.setdefault(stage, {"entries": 0, "cpu_s": 0.0, "wall_s": 0.0, "max_cpu_s": 0.0})
        row["entries"] += 1
        row["cpu_s"] += spent.get("cpu_s", 0.0)
        row["wall_s"] += spent.get("wall_s", 0.0)
        row["max_cpu_s"] = max(row["max_cpu_s"], spent.get("cpu_s", 0.0))
    return dict(sorted(out.items(), key=lambda kv: -kv[1]["cpu_s"]))


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def _parse_size(text: str) -> int:
    """--max-size: a size > 0 ('500MB', '2GiB', or bytes), by lwlspi's own parser."""
    from lwlspi.chunked import parse_bytes

    try:
        return parse_bytes(text)
    except ValueError:
        raise ValueError(f"--max-size must be a size > 0 such as 500MB or 2GiB, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.cache du | prune | profile``; a reader that closes the pipe early
    (``| head``) ends it quietly, with 0."""
    import sys

    from pipeline.errors import closed_pipe

    try:
        code = _main(argv)
        sys.stdout.flush()  # here, so a closed pipe is caught below and not at exit
        return code
    except BrokenPipeError:
        return closed_pipe()


def _main(argv: list[str] | None) -> int:
    import argparse

    from pipeline.paths import default_out

    ap = argparse.ArgumentParser(prog="python -m pipeline.cache",
                                 description="Report or bound the size of the stage cache.")
    ap.add_argument("verb", choices=("du", "prune", "profile"))
    ap.add_argument("--cache", type=Path, default=None, help="the cache folder (default <out>/.cache)")
    ap.add_argument("--out", type=Path, default=None, help="paths.out (default: the project root)")
    ap.add_argument("--older-than", type=float, default=None, metavar="DAYS",
                    help="prune: remove entries not used for this many days")
    ap.add_argument("--max-size", default=None, metavar="SIZE",
                    help="prune: then remove the least recently used entries down to SIZE (e.g. 2GiB)")
    ap.add_argument("--dry-run", action="store_true", help="prune: list what would go, remove nothing")
    a = ap.parse_args(argv)
    if a.out is not None:  # given, it must be a folder (as --cache); only the default may be missing
        out = a.out.expanduser().resolve()
        if not out.exists():
            ap.error(f"--out {out} does not exist: check the path (paths.out, the folder that holds .cache/)")
        if not out.is_dir():
            ap.error(f"--out {out} is a file, not a folder: give paths.out, the folder that holds .cache/")
    root = (a.cache or (a.out or default_out()) / ".cache").expanduser().resolve()
    if root.exists() and not root.is_dir():
        ap.error(f"--cache {root} is a file, not a cache folder")
    if a.cache is not None and not root.exists():
        ap.error(f"--cache {root} does not exist: check the path (a pipeline run creates it)")
    if a.older_than is not None and not (math.isfinite(a.older_than) and a.older_than >= 0):
        ap.error(f"--older-than must be a number of days >= 0, got {a.older_than}")
    try:
        check_cache(root)  # before any verb reads or removes anything
    except NotACacheError as e:
        ap.exit(2, f"{ap.prog}: error: {'--cache ' if a.cache is not None else ''}{e}\n")
    if a.verb == "profile":
        rows = profile(root)
        total = sum(r["cpu_s"] for r in rows.values())
        print(f"{'stage':<14}{'entries':>9}{'CPU s':>10}{'share':>8}{'mean s':>9}{'max s':>9}{'wall s':>10}   ({root})")
        for stage, r in rows.items():
            print(f"{stage:<14}{r['entries']:>9}{r['cpu_s']:>10.1f}{100 * r['cpu_s'] / max(total, 1e-9):>7.1f}%"
                  f"{r['cpu_s'] / r['entries']:>9.2f}{r['max_cpu_s']:>9.2f}{r['wall_s']:>10.1f}")
        print(f"{'total':<14}{sum(r['entries'] for r in rows.values()):>9}{total:>10.1f}")
        return 0
    if a.verb == "du":
        rows = usage(root)
        total = sum(r["bytes"] for r in rows.values())
        print(f"{'stage':<14}{'entries':>9}{'size':>12}{'oldest use':>13}   ({root})")
        for stage, r in rows.items():
            print(f"{stage:<14}{r['entries']:>9}{_human(r['bytes']):>12}{r['oldest_days']:>10} d")
        print(f"{'total':<14}{sum(r['entries'] for r in rows.values()):>9}{_human(total):>12}")
        return 0
    if a.older_than is None and a.max_size is None:
        ap.error("prune needs --older-than DAYS and/or --max-size SIZE")
    try:
        max_bytes = None if a.max_size is None else _parse_size(a.max_size)
    except ValueError as e:
        ap.error(str(e))
    in_use: list[Path] = []
    try:
        gone = prune(root, a.older_than, max_bytes, dry_run=a.dry_run, in_use=in_use)
    except PruneError as e:
        ap.exit(2, f"{ap.prog}: error: {_prune_error(root, e)}\n")
    size = sum(_size(p) for p in gone) if a.dry_run else None
    verb = "would remove" if a.dry_run else "removed"
    print(f"{verb} {len(gone)} folder(s)" + (f" ({_human(size)})" if size is not None else "") + f" from {root}")
    for p in gone if a.dry_run else []:
        print(f"  {p}")
    if in_use:
        print(f"kept {len(in_use)} entr{'y' if len(in_use) == 1 else 'ies'} in use by a running job")
    return 0


def _prune_error(root: Path, e: PruneError) -> str:
    """One line: what failed, where, and the fix."""
    import errno

    name = errno.errorcode.get(e.errno, str(e.errno))
    fix = {errno.EROFS: "the file system is read-only: remount it read-write, or prune where the cache is writable",
           errno.EACCES: "no permission: prune as the cache's owner, or give yourself write access",
           errno.EPERM: "no permission: prune as the cache's owner, or give yourself write access",
           errno.ENOSPC: "the disk is full: free some space first"}.get(e.errno, "check that folder and its file system")
    done = (f"{len(e.removed)} folder(s) removed before it" if e.removed else "nothing was removed")
    return f"cannot prune {root}: {e.strerror} ({name}) at {e.filename}; {fix} ({done}, none half-deleted)"


if __name__ == "__main__":
    import sys

    sys.exit(main())
