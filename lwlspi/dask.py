"""LWLSPI's chunked accumulation on a Dask cluster (optional: ``pip install lwlspi[dask]``).

    from lwlspi import LWLSPI
    from lwlspi.dask import fit_dask

    model = fit_dask(LWLSPI(sigma2=0.125), shards)                   # LocalCluster, 2 processes
    model = fit_dask(LWLSPI(sigma2=0.125), shards, address="tcp://scheduler:8786")

``shards`` is a list. Each item is a chunk, (y, u, y_next, j[, terminal[, sample_weight]]) as
``LWLSPI.fit_chunks`` takes them, or a callable that returns one, called on a worker (for
example ``functools.partial(load_shard, path)``), so that the data never pass through this
process. Each shard is loaded, checked and scaled once and stays on its worker; every pass of
the fit (setup, one per iteration) sends the kernel's small arguments (theta and the policy's
table) to the workers, and gets back each shard's A_k, b_k partial sums, which are added here in
shard order. The commands at the successors stay on the workers too. The result is the one of
``fit_chunks`` on the same shards with ``max_memory=None`` (every shard one chunk): the same
kernel, the same order of additions.

Not imported by ``import lwlspi``: the core needs only numpy and scipy.
"""

from __future__ import annotations

import numbers
import operator
from types import SimpleNamespace

import numpy as np

from .chunked import ChunkedLSTD, ChunkKernel
from .features import n_features
from .model import (
    LWLSPI,
    Transitions,
    chunk_moments,
    chunk_square_deviations,
    command_range,
    holdout_rows,
    merged_range,
    read_chunk,
    streamed_mean,
)
from .symmetry import check_mirror, mirror_image
from .weights import allocate_centres

__all__ = ["fit_dask"]


def fit_dask(model: LWLSPI, shards, address=None, n_workers: int = 2, client=None) -> LWLSPI:
    """Fit ``model`` (Algorithm 1) on shards held by a Dask cluster; returns the fitted model.

    address : a scheduler address (``"tcp://host:8786"``), or None for a ``LocalCluster`` of
    ``n_workers`` processes with one thread each, started and closed here. client : an open
    ``distributed.Client`` to use instead (left open).
    """
    model._check_streamed("fit_dask")
    shards = list(shards)
    if not shards:
        raise ValueError("fit_dask got no shards: pass a list of chunks or of callables returning one")
    if client is None and address is None and not (
            isinstance(n_workers, numbers.Integral) and not isinstance(n_workers, bool) and n_workers >= 1):
        raise ValueError(f"n_workers must be an integer >= 1 (worker processes of the LocalCluster), "
                         f"got {n_workers!r}: use e.g. n_workers=2")
    from distributed import Client, LocalCluster

    cluster = None
    if client is None:
        if address is None:
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            address = cluster
        own = Client(address)
    else:
        own = None
    try:
        with model._refit():  # whole or not at all, as fit and fit_chunks
            return _fit(model, shards, own or client)
    finally:
        if own is not None:
            own.close()
        if cluster is not None:
            cluster.close()


# ---- functions run on the workers ----------------------------------------------------------


def _scan(raw):
    """Rows, (R, Q), the shard's `chunk_moments` and `command_range` (as _Stream.scan takes them
    per chunk); None for a shard of no rows."""
    if raw is None:
        return None
    y, u, _, _, _, s = raw
    return y.shape[0], (y.shape[1], u.shape[1]), chunk_moments(y, s), command_range(u, s)


def _mirrored(raw, signs):
    return mirror_image(*raw, *signs)


def _square_deviations(raw, mean, equal):
    return chunk_square_deviations(raw[0], raw[5], mean, equal)


def _prepare(raw, model, a, meta):
    y, u, y_next, j, terminal, s = raw
    heldout = None
    if model.select_iterate == "heldout":
        heldout = holdout_rows(a, a + y.shape[0], model.holdout_fraction) & (s > 0)
        s = np.where(heldout, 0.0, s)
    return Transitions(y=(y - meta.obs_shift) / meta.obs_scale, u=u,
                 y_next=(y_next - meta.obs_shift) / meta.obs_scale, j=j,
                 live=(~terminal).astype(float), s=s, heldout=heldout, sigma2=meta.sigma2,
                 u_min=meta.u_min, u_max=meta.u_max, obs_shift=meta.obs_shift,
                 obs_scale=meta.obs_scale)


def _allocate(c, inv_sigma2, w_min, centres):
    return allocate_centres(c.y[c.s > 0], inv_sigma2, w_min, centres=centres)


def _held_count(c):
    """(held-out rows, rows with positive weight before the hold-out) of a prepared shard."""
    held = int(c.heldout.sum())
    return held, int((c.s > 0).sum()) + held


# ---- the pass over the shards on the cluster --------------------------------------------


class DaskLSTD(ChunkedLSTD):
    """``ChunkedLSTD`` whose chunks are the shards on the workers (futures), as are the commands."""

    def __init__(self, model, meta, centres, client, shards, offsets):
        self.client, self.shards, self.offsets = client, shards, offsets
        self._kernel_future = None
        super().__init__(model, meta, centres, rows=None, n_jobs=1)

    def _map(self, fn, u):
        """fn(kernel, shard, u_shard) on the workers for every shard; results gathered in order."""
        if self._kernel_future is None:
            self._kernel_future = self.client.scatter(self.kernel, broadcast=True)
        futures = [self.client.submit(fn, self._kernel_future, c, None if u is None else u[i], pure=False)
                   for i, c in enumerate(self.shards)]
        for (a, e), f in zip(self.offsets, futures, strict=True):
            yield a, e, f.result()

    def start(self) -> None:
        self.u_next = [self.client.submit(ChunkKernel.initial, self._kernel(), c, pure=False)
                       for c in self.shards]

    def _kernel(self):
        if self._kernel_future is None:
            self._kernel_future = self.client.scatter(self.kernel, broadcast=True)
        return self._kernel_future

    def improve(self, theta, theta_pol, improve: bool) -> float:
        table = self.model._derivative_table(theta_pol)
        self._pending = (theta, table)
        pol = None if theta_pol is theta else theta_pol  # None: the kernel reuses theta's products
        parts = [self.client.submit(ChunkKernel.improve, self._kernel(), c, self.u_next[i], theta,
                                    table, pol, improve, pure=False)
                 for i, c in enumerate(self.shards)]
        ssq, stats = 0.0, None
        for p in parts:  # in shard order
            ssq = ssq + self.client.submit(operator.getitem, p, 0, pure=False).result()
            if improve:
                st = self.client.submit(operator.getitem, p, 2, pure=False).result()[0]
                stats = st if stats is None else stats + st
        if improve:
            self.u_next = [self.client.submit(operator.getitem, p, 1, pure=False) for p in parts]
            self._ahead = (theta_pol, stats)
        return float(np.sqrt(ssq / self.s_sum))


def _fit(model, shards, client):
    # hash=False: fresh keys per fit (content-hashed keys of an earlier fit of the same shards
    # may still be in release on the scheduler: "lost dependencies")
    data = [client.scatter(s, hash=False) if not callable(s) else s for s in shards]
    raw = [client.submit(read_chunk, model, s, f"shard {i}", f"shard {i}", True, pure=False)
           for i, s in enumerate(data)]
    scans = client.gather([client.submit(_scan, r, pure=False) for r in raw])
    # shards of no rows are left out, as fit_chunks leaves out empty chunks (they add nothing)
    kept = [i for i, sc in enumerate(scans) if sc is not None]
    if not kept:
        raise ValueError("every shard is empty: fit needs at least one transition")
    raw, scans = [raw[i] for i in kept], [scans[i] for i in kept]
    dims = scans[0][1]
    for i, (_, d, _, _) in zip(kept, scans, strict=True):
        if d != dims:
            raise ValueError(f"shard {i}: y and u must have {dims[0]} and {dims[1]} columns as in "
                             f"shard {kept[0]}, got {d[0]} and {d[1]}")
    if model.mirror is not None:  # then the shards' mirror images, in order (fit_chunks' rows)
        signs = check_mirror(model.mirror, *dims)
        images = [client.submit(_mirrored, r, signs, pure=False) for r in raw]
        raw = raw + images
        scans = scans + client.gather([client.submit(_scan, r, pure=False) for r in images])
    sizes = [s[0] for s in scans]
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    offsets = list(zip(starts[:-1].tolist(), starts[1:].tolist(), strict=True))
    sigma2, u_min, u_max = model._validate_params(*dims)
    if sum(s[2][1] for s in scans) == 0:
        raise ValueError("sample_weight must have at least one positive entry over all shards")
    model._warn_constant_commands(merged_range([s[3] for s in scans]))
    shift, scale = np.zeros(dims[0]), np.ones(dims[0])
    if model.obs_scale == "std":  # as lwlspi.model._Stream.scan, in shard order
        shift, equal, divisor = streamed_mean([s[2] for s in scans])
        dev = client.gather([client.submit(_square_deviations, r, shift, equal, pure=False) for r in raw])
        sd = np.sqrt(sum(dev) / divisor)
        scale = np.where(sd > 0, sd, 1.0)
    meta = SimpleNamespace(N=int(starts[-1]), n_obs=dims[0], n_act=dims[1], M=n_features(*dims),
                           sigma2=sigma2, u_min=u_min, u_max=u_max, obs_shift=shift, obs_scale=scale)
    prepared = [client.submit(_prepare, r, model, a, meta, pure=False)
                for r, (a, _) in zip(raw, offsets, strict=True)]
    del raw
    if model.select_iterate == "heldout":
        held = client.gather([client.submit(_held_count, p, pure=False) for p in prepared])
        n_held, n_pos = sum(h for h, _ in held), sum(p for _, p in held)
        if n_held == 0 or n_held == n_pos:
            raise ValueError(
                f"holdout_fraction={model.holdout_fraction} leaves no data to fit or none to "
                f"hold out with N={meta.N} transitions: use select_iterate='train' or more data")
    if model.centres is not None:
        centres = model._allocate_stream(SimpleNamespace(n_obs=dims[0]))
    else:  # Sec. IV-A: one pass in shard order, the centres carried from shard to shard
        centres = np.empty((0, dims[0]))
        for p in prepared:
            centres = client.submit(_allocate, p, 1.0 / sigma2, model.w_min, centres, pure=False)
        centres = centres.result()
    model._set_model(meta, centres)
    model._run(DaskLSTD(model, meta, centres, client, prepared, offsets), meta.M)
    return model
