"""The statistics of (13)-(14) accumulated over chunks of transitions: memory bounded in N.

Every quantity of an iteration is a sum over the samples n (A_k, b_k, sum_n w_kn s_n, the
TD error's sum of squares) or a map of one sample (the improved command (18) at ybar_n). So
the data are taken in chunks of rows; each chunk's weights, features and partial sums are
computed, used and dropped. A chunk's work is a pure function of the chunk and of theta, so
chunks can run on threads (``n_jobs``); the partial sums are always added in chunk order,
whatever finished first, so the result does not depend on ``n_jobs``. What is kept between
iterations is O(K M^2) plus the commands at the successors, (N, Q).

The weights hat w at y and at ybar of the first chunks are kept between passes (with which
rows' successors are the next rows, one bool a row), as many as ``cache_bytes`` (half the
budget) holds; the others' are recomputed at every pass (the
in-memory path keeps three (N, K) arrays instead), or, with ``spill_dir`` (by default "auto": the
system's temp folder, where it is on a disk with room), written once to an unnamed temporary
file there and read back at every pass (the same bytes). One pass per iteration: it gives the TD error of the new theta, the improved
policy at the successors, and, with those commands, the next iteration's A_k, b_k (two
weight evaluations per chunk: at y and at ybar). The first iteration has a pass of its own.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import platform
import re
import shutil
import sys
import tempfile
import warnings
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import replace

import numpy as np

from ._errors import caller_stacklevel
from .features import n_features, quadratic_features, u_columns
from .lstd import td_bad_rows, td_errors, weighted_outer
from .weights import (
    BLOCK_ELEMENTS,
    blended_products,
    in_blocks,
    leading_columns,
    normalised_weights,
    raw_activation,
    successor_rows,
    successor_weights,
)

__all__ = ["parse_bytes", "in_memory_bytes", "chunk_rows", "even_chunks", "chunk_threads",
           "file_system_type", "auto_spill_folder"]

# K x rows of one chunk's weight matrix: 16 MB. Each numpy call of a chunk's pass gives up the
# GIL and takes it back (about 80 times a chunk), which costs a thread waiting for the other, and
# a second thread slows the first one's compute: fewer, larger chunks, fewer handovers. 2^20
# weights rather than 2^19 (stop 33: 2 cores, 10^6 samples, 45 models, passes of each size
# interleaved in one fit) were 4-8 % faster with 2 threads and 1-2 % with 1; 2^21 rather than
# 2^20 (stop 35, fits of 10^7 samples and 45 models, 1 and 2 threads alternated, two runs of each
# size) made 2 threads 1.92-1.94x as fast as 1 against 1.69-1.82x (a chunk's compute 2-6 %
# slower on 2 threads than on 1, against 11-20 %), and at 10^6 1.81-1.87x against 1.76-1.77x;
# 1 thread as fast; 2^22 no faster at 10^7 and slower at 10^6 (docs/lwlspi.md, "Memory and cores")
_CHUNK_ELEMENTS = 1 << 21
# With threads, the weights are computed (weights.in_blocks) in larger blocks: a quarter of the
# numpy calls, so less time holding the GIL (the threads' limit; measured faster on 2 workers,
# slower on 1)
_BLOCK_ELEMENTS_THREADS = 1 << 18
# Outer products of a chunk's weighted sums (lstd.weighted_outer) are formed and multiplied in
# blocks of about this many values (2 MB), not the in-memory pass's 32768 rows: a block then stays
# in cache for its matrix product rather than being written to memory and read back (at 10^6
# samples and 45 models, fits in fresh processes 4-7 % faster per iteration with 1 worker and
# 5-7 % with 2). A different order of summation from the in-memory pass, which only a fit of
# more than one chunk takes.
_OUTER_ELEMENTS = 1 << 18


# The interpreter's switch interval while chunks run on threads (Python's default is 5 ms): a
# thread back from a numpy call waits at most this long for the GIL held by another thread's
# Python code. Measured on 2 cores, 2e6 samples, 45 models: 2 threads 12 % faster per
# iteration than at 5 ms (benchmarks/bench_scale.py); 1 thread does not switch.
_THREAD_SWITCH_S = 2e-4


@contextmanager
def _switch_interval(seconds):
    """sys.setswitchinterval(min(current, seconds)) for the block, then the old value again."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(min(old, seconds))
    try:
        yield
    finally:
        sys.setswitchinterval(old)


# glibc's mallopt(M_ARENA_MAX, n). By default each thread gets an allocation arena of its own, and
# the chunks' arrays freed in a thread's arena are given back to the kernel and faulted in again at
# the next chunk; with one arena the threads reuse the pages either freed (docs/lwlspi.md, "Memory
# and cores": 2 threads 1.66-1.87x as fast as 1, against 1.53-1.67x, and a lower peak RSS).
_M_ARENA_MAX = -8
_arena_set = False


def _one_malloc_arena() -> None:
    """Before the first threaded pass: glibc's arenas limited to one, for the rest of the process
    (glibc fixes the limit when it first needs a second arena). Left alone where the user chose
    (MALLOC_ARENA_MAX, or glibc.malloc.arena_max in GLIBC_TUNABLES) and on other C libraries."""
    global _arena_set
    if _arena_set:
        return
    _arena_set = True
    if ("MALLOC_ARENA_MAX" in os.environ or "arena_max" in os.environ.get("GLIBC_TUNABLES", "")
            or platform.libc_ver()[0] != "glibc"):
        return
    try:
        ctypes.CDLL(None).mallopt(_M_ARENA_MAX, 1)
    except (OSError, AttributeError):  # no mallopt in this process's C library: nothing to tune
        pass


def _times_s(w, s) -> np.ndarray:
    """w (n, K) times each row's sample weight s (n,), as a transposed view (K, n) (BLAS takes it
    as it is, no copy). Where every s is 1 (no held-out rows, no sample weights), w itself: x * 1.0
    is x, bit for bit, and the (n, K) product would be one more array written and read per chunk."""
    return (w if np.all(s == 1.0) else w * s[:, None]).T


def parse_bytes(value) -> int | None:
    """'2GB', '512MB', '1.5GiB', 10**9 -> bytes; None -> None (no budget: one pass in memory)."""
    if value is None:
        return None
    if isinstance(value, bool):
        raise ValueError(f"max_memory must be None, a number of bytes or a size such as '2GB', got {value!r}")
    if isinstance(value, int | np.integer):
        n = int(value)
    elif isinstance(value, float | np.floating) and np.isfinite(value) and float(value).is_integer():
        n = int(value)  # 1e16 or 1.5e9: a whole number of bytes written as a float
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)(i?)[bB]?\s*", str(value))
        if not m:
            raise ValueError(
                f"max_memory must be None, a number of bytes or a size such as '2GB' or "
                f"'512MB', got {value!r}"
            )
        base = 1024 if m.group(3) else 1000
        n = int(float(m.group(1)) * base ** " kmgt".index(m.group(2).lower() or " "))
    if n <= 0:
        raise ValueError(f"max_memory must be at least 1 byte, got {value!r}: use e.g. '2GB' or None")
    return n


def in_memory_bytes(N, K, M) -> int:
    """Working memory of the in-memory path: three (N, K) weight arrays, two transient ones while
    they are computed, Phi and Phi_next, and one (32768, M^2) block of outer products."""
    return 8 * (N * (5 * K + 4 * M + 8) + min(N, 32768) * M * M)


def _row_bytes(K, M) -> int:
    """Working memory of one row of a chunk being computed: its weights, features and products."""
    return 8 * (6 * K + M * M + 4 * M + 16)


def chunk_rows(budget, K, M) -> int:
    """Rows per chunk: two chunks' working set within half the budget (the other half keeps
    weights between passes, ``cache_bytes``), at most about 16 MB of weights."""
    return int(max(1, min(budget // (4 * _row_bytes(K, M)), max(256, _CHUNK_ELEMENTS // max(K, 1)))))


def even_chunks(N, rows) -> int:
    """Rows per chunk for N rows in chunks of at most `rows`: ceil(N / n) for n, the number of
    such chunks, rounded up to even when it is more than one. The chunks are then of nearly
    equal size, and an even number of them wherever a chunk has at least as many rows as there
    are chunks (at the default budget and K = 45, any N up to 2 10^9), so that two threads end a
    pass together: at N = 10^7 and K = 45, 215 chunks of 46603 rows would leave one thread the
    215th alone, 216 of 46297 do not. N alone decides, so every n_jobs gives the same chunks and
    the same bytes."""
    rows = max(int(rows), 1)
    n = -(-N // rows)
    if n <= 1:
        return rows
    return -(-N // (n + n % 2))


def chunk_threads(budget, rows, K, M, n_jobs) -> int:
    """Threads that compute chunks at once: n_jobs, or fewer where their working sets would pass
    half the budget (a small budget: two). Results do not depend on it (a fixed order)."""
    if budget is None or n_jobs <= 1:
        return n_jobs
    return int(max(1, min(n_jobs, (budget // 2) // (rows * _row_bytes(K, M)))))


# File systems whose files live in memory: a spill there would hold the weights in RAM (or swap)
# after all, against the budget the chunks are for
_MEMORY_FILE_SYSTEMS = frozenset({"tmpfs", "ramfs", "devtmpfs", "hugetlbfs"})


def file_system_type(folder) -> str | None:
    """The type of the file system that holds ``folder`` ("ext4", "tmpfs", ...): the mount whose
    device number is the folder's, in /proc/self/mountinfo. None where that cannot be read
    (not Linux, or a device no mount lists, such as a btrfs subvolume mounted with its parent)."""
    try:
        dev = os.stat(folder).st_dev
        with open("/proc/self/mountinfo", encoding="utf-8", errors="replace") as f:
            lines = f.readlines()
    except OSError:
        return None
    device = f"{os.major(dev)}:{os.minor(dev)}"
    for line in lines:  # "id parent major:minor root mount options [optional...] - type source ..."
        fields, sep, rest = line.partition(" - ")
        fields = fields.split()
        if sep and len(fields) > 2 and fields[2] == device and rest.split():
            return rest.split()[0]
    return None


def auto_spill_folder(nbytes) -> str | None:
    """spill_dir="auto": the system's temp folder (``tempfile.gettempdir()``, so TMPDIR) if a file
    of ``nbytes`` there would be on a disk, not in memory (tmpfs, ramfs: ``file_system_type``),
    would take at most half its free space, and can be written by position (os.pwritev: Linux,
    BSD); else None, and the weights are recomputed at every pass (the same bytes)."""
    if not hasattr(os, "pwritev"):
        return None
    try:
        folder = tempfile.gettempdir()  # FileNotFoundError where no temp folder is writable
        kind = file_system_type(folder)
        free = shutil.disk_usage(folder).free
    except OSError:
        return None
    if kind is None or kind in _MEMORY_FILE_SYSTEMS:
        return None
    return folder if 2 * nbytes <= free else None


_POPULATE = getattr(mmap, "MAP_POPULATE", 0)  # Linux: map every page at once, not on first touch


class _Spill:
    """hat w at y and at ybar of the chunks beyond the memory cache, in one unnamed temporary file
    in ``folder`` (the kernel removes it when it is closed, or when the process ends): each
    chunk's arrays are written on first use and read back at every later pass. Writes are
    positioned (pwritev) and reads map the pages, so threads share the file. If a write fails (a full disk),
    one RuntimeWarning, and the chunks not written are recomputed: the same results, slower."""

    def __init__(self, folder, N, K):
        self.file = tempfile.TemporaryFile(dir=folder)
        self.fd, self.N, self.K = self.file.fileno(), N, K
        self.folder, self.failed = folder, False

    def chunk(self, a, e) -> _SpilledChunk:
        return _SpilledChunk(self, a, e)

    def close(self) -> None:
        self.file.close()


def _open_spill(spill_dir, N, K, nbytes) -> _Spill | None:
    """The spill file for ``spill_dir``: in a folder given, as given (LWLSPI checked it); with
    "auto", in the folder ``auto_spill_folder`` picks, or None (the weights recomputed) where it
    picks none or the file cannot be created there."""
    if not (isinstance(spill_dir, str) and spill_dir == "auto"):
        return _Spill(spill_dir, N, K)
    folder = auto_spill_folder(nbytes)
    try:
        return None if folder is None else _Spill(folder, N, K)
    except OSError:
        return None


class _SpilledChunk:
    """The chunk cache of rows a:e (``Transitions.cache``) on a ``_Spill``: ``at in``, get, set.
    The weights ("y", "y_next") go to the file; the successor rows ("shared", n bools) stay in
    memory."""

    def __init__(self, spill, a, e):
        self.spill, self.a, self.e, self.written = spill, a, e, set()
        self.memory = {}

    def _offset(self, at) -> int:
        return 8 * self.spill.K * (self.a + (self.spill.N if at == "y_next" else 0))

    def __contains__(self, at) -> bool:
        return at in self.written or at in self.memory

    def __getitem__(self, at) -> np.ndarray:
        if at in self.memory:
            return self.memory[at]
        # mapped, not copied: the pages come straight from the page cache, and they are unmapped
        # (out of the resident set) when the array is dropped
        offset, shape = self._offset(at), (self.e - self.a, self.spill.K)
        start = offset - offset % mmap.ALLOCATIONGRANULARITY
        length = offset - start + 8 * shape[0] * shape[1]
        view = mmap.mmap(self.spill.fd, length, flags=mmap.MAP_SHARED | _POPULATE, prot=mmap.PROT_READ,
                         offset=start)
        return np.frombuffer(view, dtype=np.float64, count=shape[0] * shape[1],
                             offset=offset - start).reshape(shape)

    def __setitem__(self, at, w) -> None:
        if at not in ("y", "y_next"):
            self.memory[at] = w
            return
        spill = self.spill
        if spill.failed:
            return
        try:
            done = os.pwritev(spill.fd, [np.ascontiguousarray(w)], self._offset(at))
        except OSError as e:
            done, why = -1, e.strerror
        else:
            why = "a short write"
        if done != w.nbytes:
            spill.failed = True
            warnings.warn(f"spill_dir {spill.folder!r}: cannot write the weights ({why}); the chunks "
                          f"not written are recomputed at every pass (the same results, slower): "
                          f"free disk space there or pass another spill_dir", RuntimeWarning,
                          stacklevel=caller_stacklevel())
            return
        self.written.add(at)


def _cached(c, key, compute):
    """c.cache[key] (a chunk's memory or spill cache), filled with compute() on first use; compute()
    at every call where the chunk has no cache."""
    cache = c.cache
    if cache is not None and key in cache:
        return cache[key]
    value = compute()
    if cache is not None:
        cache[key] = value
    return value


class ChunkKernel:
    """The per-chunk work of one pass: pure functions of a chunk, its commands and theta.

    Holds only what does not change during a fit (the model's settings, the centres), so it
    can be shipped once to threads or to other processes (lwlspi.dask). A chunk is a
    ``Transitions`` of some rows; u : the commands at its successors (n, Q).
    """

    def __init__(self, model, centres, n_obs, n_act, threads=False):
        self.model, self.centres = model, centres
        self.block = _BLOCK_ELEMENTS_THREADS if threads else BLOCK_ELEMENTS
        self.inv_sigma2 = 1.0 / model.sigma2_
        self.Q, self.M = n_act, n_features(n_obs, n_act)
        self.u_cols = u_columns(n_obs, n_act)
        self.y_cols = np.setdiff1d(np.arange(self.M), self.u_cols)

    def hat_w(self, c, at, W_y=None, shared=None):
        """hat w (n, K) at the chunk's y (at="y") or y_next (at="y_next"); from the chunk's cache
        when it has one (filled on first use: the same arrays as a recomputation). W_y : hat w
        at y, when the caller has it: the successors that are the next row's y copy its row
        (shared : which, ``successor_rows``, when the caller has it too)."""
        def compute():
            if at == "y":
                return in_blocks(normalised_weights, c.y, self.centres, self.inv_sigma2, self.block)
            if W_y is not None:
                return successor_weights(normalised_weights, c.y, c.y_next, W_y, self.centres,
                                         self.inv_sigma2, self.block, shared)
            return in_blocks(normalised_weights, c.y_next, self.centres, self.inv_sigma2, self.block)

        return _cached(c, at, compute)

    @staticmethod
    def outer(W, P, Pcols) -> np.ndarray:
        """``weighted_outer`` in blocks of about _OUTER_ELEMENTS products (a fixed order of
        summation: the same bytes whatever the chunk's neighbours or n_jobs)."""
        return weighted_outer(W, P, Pcols, block=max(256, _OUTER_ELEMENTS // (P.shape[1] * Pcols.shape[1])))

    def successors(self, c) -> np.ndarray:
        """``successor_rows(c.y, c.y_next)``, from the chunk's cache when it has one (filled on
        first use): it does not depend on the policy, and it was a twentieth of a pass."""
        return _cached(c, "shared", lambda: successor_rows(c.y, c.y_next))

    def data_weights(self, c):
        """W (K, n): the weights of (13) (hat w, or w with normalise_weights=False) times s."""
        if self.model.normalise_weights:
            w = self.hat_w(c, "y")
        else:
            w = in_blocks(raw_activation, c.y, self.centres, self.inv_sigma2, self.block)
        return _times_s(w, c.s)

    def initial(self, c):
        """Alg. 1 line 2: pi_0 at the chunk's successors."""
        return self.model._initial_at(c.y_next)

    def setup(self, c):
        """Alg. 1 line 1: the chunk's A^phi_k, b_k, y-only columns of sum w phi phibar^T, weight."""
        W = self.data_weights(c)
        Phi = quadratic_features(c.y, c.u)
        fixed = quadratic_features(c.y_next, np.zeros((c.y.shape[0], self.Q)))[:, self.y_cols]
        return (self.outer(W, Phi, Phi),                              # A^phi_k = Phi^T W_k Phi
                W @ (Phi * c.j[:, None]),                              # b_k = Phi^T W_k j
                self.outer(W, Phi, fixed * c.live[:, None]),          # y-only columns of phibar
                W.sum(axis=1), np.sum(c.s))

    def statistics(self, c, u, theta_old, W=None, Phi=None, W_next=None, blend_next=None):
        """Alg. 1 lines 4-6 on the chunk: the u-columns of sum w phi phibar^T (or b_k, blended).

        W, Phi, W_next : the chunk's data weights, features and successor weights, when the
        caller has them already (``improve``); blend_next : W_next @ theta_old, likewise."""
        model = self.model
        W = self.data_weights(c) if W is None else W
        Phi = quadratic_features(c.y, c.u) if Phi is None else Phi
        Phi_next = quadratic_features(c.y_next, u)  # line 4
        if model.evaluation == "blended":
            q_next = 0.0
            if theta_old is not None:
                if blend_next is None:
                    if W_next is None:
                        W_next = self.hat_w(c, "y_next")
                    blend_next = W_next @ theta_old
                q_next = np.einsum("nm,nm->n", Phi_next, blend_next)
            return (W @ (Phi * (c.j + model.gamma * c.live * q_next)[:, None]),)
        return (self.outer(W, Phi, Phi_next[:, self.u_cols] * c.live[:, None]),)

    def td_squares(self, c, u, theta, table):
        """s delta^2 of the TD error (6) of theta under the commands u, and what it was computed
        from: (s delta^2 (n,), blended table at the successors (n, M + .), hat w at the data
        (n, K), hat w at the successors (n, K), Phi (n, M))."""
        shared = self.successors(c)
        W_pred = self.hat_w(c, "y")
        W_next = self.hat_w(c, "y_next", W_pred, shared)
        blended, theta_at = blended_products(W_pred, W_next, theta, table, shared)
        Phi = quadratic_features(c.y, c.u)
        Phi_next = quadratic_features(c.y_next, u)
        delta = td_errors(theta, Phi, Phi_next, W_pred, blended[:, : self.M], c.j, c.live,
                           self.model.gamma, theta_at)
        return c.s * delta * delta, blended, W_pred, W_next, Phi

    def improve(self, c, u, theta, table, theta_pol, improve):
        """One pass over the chunk for the end of an iteration and the start of the next: the sum
        of s delta^2 (TD error of theta), and, if improve, line 9 ((18) of theta_pol at the
        successors) and lines 4-6 of the next iteration for those commands (``statistics``
        with the weights computed here). theta_pol None: theta itself (no damping), whose
        blended successor value is then computed once. Returns (sum, u_new or None, statistics
        or None)."""
        sq, blended, W_pred, W_next, Phi = self.td_squares(c, u, theta, table)
        if not improve:
            return np.sum(sq), None, None
        u_new = self.model._greedy_from_blend(blended[:, self.M :], c.y_next)
        W = None
        if self.model.normalise_weights:  # the data weights are hat w times s: no second exp
            W = _times_s(W_pred, c.s)
        blend_next = None
        if theta_pol is None and self.model.evaluation == "blended":  # W_next @ theta, its own bytes
            blend_next = leading_columns(blended, W_next, theta)
        pol = theta if theta_pol is None else theta_pol
        return np.sum(sq), u_new, self.statistics(c, u_new, pol, W, Phi, W_next, blend_next)

    def bellman_squares(self, c, thetas, tables, weights=None):
        """Sum over the chunk's selection rows of the squared Bellman residual of every theta.

        weights : (hat w at y, hat w at y_next) of the chunk's rows, when the caller has them (the
        in-memory pass: the same bytes, a row's weights depending on that row alone)."""
        model = self.model
        r = c.heldout if c.heldout is not None else c.s > 0
        y, y_next = c.y[r], c.y_next[r]
        if weights is not None:
            Wt, Wn = (w if r.all() else w[r] for w in weights)
        else:
            Wt = normalised_weights(y, self.centres, self.inv_sigma2)
            Wn = successor_weights(normalised_weights, y, y_next, Wt, self.centres, self.inv_sigma2)
        Phi = quadratic_features(y, c.u[r])
        out = np.empty(len(thetas))
        for i, (theta, table) in enumerate(zip(thetas, tables, strict=True)):
            q = np.einsum("nm,nm->n", Phi, Wt @ theta)
            u_star = model._greedy(theta, Wn, y_next, table)
            q_next = np.einsum("nm,nm->n", quadratic_features(y_next, u_star), Wn @ theta)
            delta = q - (c.j[r] + model.gamma * c.live[r] * q_next)
            out[i] = np.sum(delta * delta)
        return out, np.count_nonzero(r)


class ChunkedLSTD:
    """The same interface as the in-memory pass of ``lwlspi.model``, over chunks of the data.

    model : the LWLSPI being fitted; data : anything with ``N``, ``n_obs``, ``n_act``, ``M``
    and ``chunks(rows)`` yielding (a, e, chunk) for global rows a:e, chunk a ``Transitions`` of
    those rows (in-memory arrays, or a re-read source); centres : (K, R); rows : rows per
    chunk; n_jobs : threads over chunks. The subclass in lwlspi.dask runs the same kernel
    on a Dask cluster (``_map`` and the commands' storage are what differ).
    """

    def __init__(self, model, data, centres, rows, n_jobs=1, cache_bytes=0, spill_dir=None):
        self.model, self.data, self.centres = model, data, centres
        self.kernel = ChunkKernel(model, centres, data.n_obs, data.n_act, threads=n_jobs != 1)
        self.Q, self.M = data.n_act, data.M
        K = centres.shape[0]
        self.theta_shape = (K, self.M)
        self.rows, self.n_jobs = rows, n_jobs
        # the first chunks keep their hat w at y and at ybar between passes, within cache_bytes
        n_cached = 0
        if cache_bytes and model.normalise_weights:
            n_cached = min(int(cache_bytes // ((16 * K + 1) * rows)), -(-data.N // rows))
        self.caches = [{} for _ in range(n_cached)]
        self.spill, self._spilled = None, []  # the other chunks' weights in a file, if spill_dir
        if spill_dir is not None and model.normalise_weights and n_cached * rows < data.N:
            # the file's pages beyond the memory cache's rows are the ones written
            self.spill = _open_spill(spill_dir, data.N, K, 16 * K * (data.N - n_cached * rows))
        self._pool = self._blas = None  # the threads and their BLAS limit, kept until close()
        # ---- Alg. 1 line 1: the statistics that do not depend on the policy, chunk by chunk
        try:
            A_phi, b, A_next_y, total, self.s_sum = self._reduce(lambda k, c, u: k.setup(c), None)
        except BaseException:
            self.close()
            raise
        self.A_phi, self.b, self.total_weight = A_phi, b, total
        self.A_next = np.zeros_like(A_phi)
        self.A_next[:, :, self.kernel.y_cols] = A_next_y
        self.diag_phi = np.einsum("kii->ki", A_phi)

    # -- the map over chunks and the reduction in a fixed order ------------------------

    def _threads(self) -> ThreadPoolExecutor:
        """The pool of n_jobs threads, started at the first threaded pass and kept, with BLAS at
        one thread, until ``close``: a pool and a BLAS limit made at every pass cost 1-6 ms
        before both threads ran (at 10^6 samples, up to 2.5 % of a pass)."""
        if self._pool is None:
            from threadpoolctl import threadpool_limits

            _one_malloc_arena()
            self._blas = threadpool_limits(limits=1)
            self._pool = ThreadPoolExecutor(self.n_jobs)
        return self._pool

    def _map(self, fn, u):
        """fn(kernel, chunk, u[a:e]) for every chunk, in chunk order; threads when n_jobs > 1
        (BLAS at one thread each), at most 2 n_jobs chunks in flight, the chunks read here."""
        k = self.kernel

        def args(a, e, c):
            return k, c, None if u is None else u[a:e]

        chunks = ((a, e, replace(c, cache=self._cache(i, a, e)))
                  for i, (a, e, c) in enumerate(self.data.chunks(self.rows)))
        if self.n_jobs == 1:
            for a, e, c in chunks:
                yield a, e, fn(*args(a, e, c))
            return
        pool = self._threads()
        with _switch_interval(_THREAD_SWITCH_S):
            pending = deque()
            for a, e, c in chunks:
                pending.append((a, e, pool.submit(fn, *args(a, e, c))))
                if len(pending) >= 2 * self.n_jobs:
                    a0, e0, f = pending.popleft()
                    yield a0, e0, f.result()
            while pending:
                a0, e0, f = pending.popleft()
                yield a0, e0, f.result()

    def _cache(self, i, a, e):
        """Chunk i's (rows a:e) weight cache: in memory, on the spill file, or None."""
        if i < len(self.caches):
            return self.caches[i]
        if self.spill is None:
            return None
        if i - len(self.caches) >= len(self._spilled):
            self._spilled.append(self.spill.chunk(a, e))
        return self._spilled[i - len(self.caches)]

    def close(self) -> None:
        """Stop the threads (the chunks queued dropped, those running finished), restore BLAS's
        threads, and remove the spill file, if any (also done when the process ends)."""
        pool, blas, self._pool, self._blas = self._pool, self._blas, None, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if blas is not None:
            blas.restore_original_limits()
        if self.spill is not None:
            self.spill.close()
            self.spill = None

    def _reduce(self, fn, u):
        """The element-wise sum over chunks of fn's tuple of arrays, added in chunk order."""
        total = None
        for _, _, part in self._map(fn, u):
            total = list(part) if total is None else [t + p for t, p in zip(total, part, strict=True)]
        return total

    # -- the interface of fit's loop ---------------------------------------------------

    def start(self) -> None:
        """Alg. 1 line 2: pi_0 at the successors, (N, Q)."""
        self.u_next = np.empty((self.data.N, self.Q))
        for a, e, u0 in self._map(lambda k, c, u: k.initial(c), None):
            self.u_next[a:e] = u0

    def statistics(self, theta_old):
        """Alg. 1 lines 4-6, summed over the chunks in order: A_k (K, M, M), b_k (K, M).

        After ``improve`` the sums were made in its pass already (for theta_old = its theta_pol)."""
        ahead, self._ahead = getattr(self, "_ahead", None), None
        if ahead is not None and ahead[0] is theta_old:
            part = ahead[1]
        else:
            (part,) = self._reduce(lambda k, c, u: k.statistics(c, u, theta_old), self.u_next)
        if self.model.evaluation == "blended":
            return self.A_phi, part
        self.A_next[:, :, self.kernel.u_cols] = part
        return self.A_phi - self.model.gamma * self.A_next, self.b

    def improve(self, theta, theta_pol, improve: bool) -> float:
        """The TD error (6) of theta (RMS), and, if improve, line 9: (18) of theta_pol at ybar."""
        table = self.model._derivative_table(theta_pol)
        self._pending = (theta, table)
        new = np.empty_like(self.u_next) if improve else None
        ssq, stats = 0.0, None
        pol = None if theta_pol is theta else theta_pol  # None: the kernel reuses theta's products
        for a, e, (part, u_new, st) in self._map(
                lambda k, c, u: k.improve(c, u, theta, table, pol, improve), self.u_next):
            ssq = ssq + part
            if improve:
                new[a:e] = u_new
                stats = st[0] if stats is None else stats + st[0]
        if improve:
            self.u_next = new
            self._ahead = (theta_pol, stats)
        return float(np.sqrt(ssq / self.s_sum))

    def td_models(self) -> np.ndarray:
        """After a non-finite TD error: the models nearest (largest hat w) to the bad samples (one
        pass that keeps two numbers a row, so it stays within the budget)."""
        theta, table = self._pending

        def nearest(k, c, u):  # s delta^2 and each row's largest hat w: O(n) kept, not (n, K)
            with np.errstate(over="ignore", invalid="ignore"):  # in the thread that computes
                sq, _, w, _, _ = k.td_squares(c, u, theta, table)
            return sq, np.argmax(w, axis=1)

        sq, near = zip(*(part for _, _, part in self._map(nearest, self.u_next)), strict=True)
        with np.errstate(over="ignore", invalid="ignore"):
            bad = td_bad_rows(np.concatenate(sq))
        return np.unique(np.concatenate(near)[bad])

    def bellman_residuals(self, thetas) -> list[float]:
        """The selection score of every theta: the RMS Bellman residual over the selection rows,
        summed over the chunks (``ChunkKernel.bellman_squares``)."""
        tables = [self.model._derivative_table(t) for t in thetas]
        ssq, count = self._reduce(lambda k, c, u: k.bellman_squares(c, thetas, tables), None)
        return [float(v) for v in np.sqrt(ssq / count)]
