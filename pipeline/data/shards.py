"""A dataset in several Parquet files ("shards"), read chunk by chunk, never all at once.

A big log is often written as many files: ``logs/part-00000.parquet``, ``part-00001``, ...
Each shard is a dataset file of its own (`pipeline.data.dataset` format, with its
``lwlspi.dataset`` metadata), and the dataset is their rows in the order of the file names
(sorted as strings: zero-pad the numbers). Every shard has the same columns (by name, in the
types read_dataset casts them to: an int32 episode or a float32 cost is read as int64 / float64)
and the same n_obs, n_act, n_state, action_bounds and sample_period; an episode may run on
from the end of one shard into the start of the next, but may not come back later.

    paths = shard_paths("logs/")                # or "logs/part-*.parquet", "logs/**/*.parquet"
    meta = inspect(paths)                       # footers only: shapes, bounds, equal schemas
    validate(paths)                             # each shard read and checked, one at a time
    for y, u, y_next, j, terminal, w in learner_chunks(paths)(): ...

At most one shard is held in memory (validation, noise), or one batch of rows (`BATCH_ROWS`,
the fit and the diagnostics): a shard must fit in memory, the dataset need not.

Noise on shards (`noisy_shards`) has two passes: the population variance of each column over
all shards (combined batch by batch, Chan et al.), then per shard the noise of
`pipeline.data.noise` at that variance. The law is the same as the single-file noise; the
draws are not (they are drawn shard by shard: y's, then j's, per shard), so a sharded dataset
and the same rows in one file get different noise for the same seed.
"""

from __future__ import annotations

import glob
import os
import re
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.data.dataset import (
    METADATA_KEY,
    DatasetError,
    column_numpy,
    parquet_error,
    read_dataset,
    read_metadata,
    write_dataset,
)

# The reader's own type checks and casts, applied to a shard's footer (an empty table of its
# schema), so that shards are compared as read_dataset reads them. Private to dataset.py, which is
# a stage source of every task: make them public there at the next change that re-keys it.
from pipeline.data.dataset import _check_table as _check_types
from pipeline.data.dataset import _documented_types as _read_types

SHARD_NAME = "shard-{:05d}.parquet"  # a shard's name inside a cache entry
BATCH_ROWS = 1 << 16                 # rows per chunk read for the fit and the diagnostics
_GLOB = set("*?[")
_SAME = ("n_obs", "n_act", "n_state", "action_bounds", "sample_period", "control_period")
LEARNER = ("observation", "action", "next_observation", "cost", "terminated")


def is_sharded(spec: str | os.PathLike) -> bool:
    """True when `spec` (a data.path) is a folder or a glob pattern, not one file. A path that
    exists is taken as it is, even when its name holds ``[``, ``?`` or ``*`` (``run[1].parquet``)."""
    text = str(spec)
    path = Path(text).expanduser()
    if path.is_dir():
        return True
    if path.exists():
        return False
    return bool(_GLOB & set(text))


def shard_paths(spec: str | os.PathLike) -> list[Path]:
    """The shards of a folder (its *.parquet files, as the shell's ``folder/*.parquet``: hidden
    files left out) or of a glob, sorted as strings.

    Raises DatasetError when nothing matches or a match is not a .parquet file (e.g. a folder
    named x.parquet)."""
    text = str(Path(str(spec)).expanduser())
    folder = Path(text).is_dir()
    pattern = os.path.join(glob.escape(text), "*.parquet") if folder else text
    paths = [Path(p) for p in sorted(glob.glob(pattern, recursive=True))]
    if not paths and folder:
        deeper = os.path.join(glob.escape(text), "**", "*.parquet")
        nested = sorted(glob.glob(deeper, recursive=True))
        if nested:  # e.g. a Hive layout, folder/episode_group=3/part.parquet
            where = os.path.relpath(nested[0], text)
            suggest = os.path.join(glob.escape(str(spec).rstrip("/" + os.sep)), "**", "*.parquet")
            raise DatasetError(f"{spec}: the folder holds no .parquet shard at its top level, but its "
                               f"subfolders hold {len(nested)} .parquet file(s) (e.g. {where}); fix: give "
                               f"them as one glob, data.path='{suggest}' (quoted), or point data.path "
                               "at one subfolder")
        raise DatasetError(f"{spec}: the folder holds no .parquet shard; fix: point data.path "
                           "at a folder of dataset shards (*.parquet) or at one file")
    if not paths:
        raise DatasetError(f"{spec}: the glob matches no file; fix: check the pattern (quote "
                           "it on the command line, e.g. data.path='logs/part-*.parquet')")
    other = [p for p in paths if p.suffix.lower() != ".parquet" or not p.is_file()]
    if other:
        what = "a folder" if other[0].is_dir() else "not a .parquet file"
        raise DatasetError(f"{spec}: {'the folder holds' if folder else 'the glob matches'} {other[0]}, "
                           f"which is {what}; fix: " + ("move it out of the folder of shards, or give a glob "
                           "of the shards" if folder else "narrow the pattern to the shards, e.g. 'logs/*.parquet'"))
    return [p.resolve() for p in paths]


def _shape(meta: dict[str, Any]) -> dict[str, Any]:
    return {k: meta.get(k) for k in _SAME}


def _columns(path: Path, schema: pa.Schema, meta: dict[str, Any]) -> dict[str, pa.DataType]:
    """Each column's type as `read_dataset` reads it (by name: the order does not matter): a
    dataset column the reader casts (an int32 episode, a float32 cost, a plain list) in its
    documented type, any other column as stored. A type the reader refuses raises its DatasetError."""
    empty = schema.empty_table()
    _check_types(path, empty, meta)
    return {f.name: f.type for f in _read_types(empty, meta).schema}


def _column_difference(schema: pa.Schema, cols: dict, first_schema: pa.Schema,
                       first_cols: dict) -> tuple[str, str] | None:
    """The first difference between a shard's columns as read and the first shard's, as
    (what differs, the fix); None if they are the same (in any order)."""
    missing = [c for c in first_cols if c not in cols]
    extra = [c for c in cols if c not in first_cols]
    if missing or extra:
        what = "; ".join(
            ([f"no column {', '.join(map(repr, missing))} (the first shard has "
              f"{'it' if len(missing) == 1 else 'them'})"] if missing else [])
            + ([f"column {', '.join(map(repr, extra))} {'is' if len(extra) == 1 else 'are'} not in "
                "the first shard"] if extra else []))
        return what, "write every shard with the same columns"
    name = next((c for c in first_cols if cols[c] != first_cols[c]), None)
    if name is None:
        return None
    return (f"column {name!r} is {schema.field(name).type} (first shard: {first_schema.field(name).type}), "
            "types the reader does not cast to one",
            f"write the column {name!r} with one type in every shard")


def inspect(paths: Sequence[Path]) -> dict[str, Any]:
    """The metadata of the first shard, after checking from the footers alone (no data read)
    that every shard is a dataset file with the same columns (by name, in the types the reader
    casts them to: an int32 episode in one shard and int64 in another are the same), shapes and
    bounds.

    Returns that metadata with ``n_rows`` the total and ``shards`` the number of shards."""
    first_meta: dict[str, Any] | None = None
    first_cols: dict = {}
    total = 0
    for path in paths:
        try:
            pfile = pq.ParquetFile(path)
        except (pa.ArrowException, OSError) as exc:
            raise parquet_error(path, exc, "copy the shard again") from None
        schema = pfile.schema_arrow
        if METADATA_KEY not in (schema.metadata or {}):
            raise DatasetError(f"{path}: a shard without '{METADATA_KEY.decode()}' metadata; fix: "
                               "write every shard with pipeline.data.dataset.write_dataset (a plain "
                               "Parquet file is read only as a single data.path)")
        meta = read_metadata(path, schema)
        if first_meta is None:
            first, first_meta, first_schema = path, meta, schema
            first_cols = _columns(path, schema, meta)
        else:
            key = next((k for k in _SAME if meta.get(k) != first_meta.get(k)), None)
            if key is not None:
                raise DatasetError(f"{path}: its schema differs from the first shard {first}: {key} "
                                   f"{meta.get(key)!r} (first shard: {first_meta.get(key)!r}); fix: "
                                   "write every shard with the same columns and metadata")
            differs = _column_difference(schema, _columns(path, schema, meta), first_schema, first_cols)
            if differs is not None:
                raise DatasetError(f"{path}: its schema differs from the first shard {first}: "
                                   f"{differs[0]}; fix: {differs[1]}")
        total += pfile.metadata.num_rows
    assert first_meta is not None, "inspect needs at least one shard"
    return dict(first_meta, n_rows=total, shards=len(paths))


def validate(paths: Sequence[Path]) -> dict[str, int]:
    """Read and check every shard as `read_dataset` does (one at a time), and that no episode
    comes back after another began. Raises DatasetError naming the shard; returns counts."""
    inspect(paths)
    seen: dict[int, int] = {}  # episode -> the last shard (index) that holds it
    last = None
    rows = 0
    for i, path in enumerate(paths):
        ds = read_dataset(path)
        episode = ds.frame["episode"].to_numpy()
        rows += episode.size
        if not episode.size:
            continue
        firsts = episode[np.r_[True, episode[1:] != episode[:-1]]]
        back = [int(e) for e in firsts if int(e) in seen and not (e == firsts[0] and e == last)]
        if back:
            raise DatasetError(_episode_back(paths, i, back[0], seen[back[0]], last))
        seen.update((int(e), i) for e in firsts)
        last = int(episode[-1])
    return {"n_rows": rows, "n_episodes": len(seen)}


def _natural(name: str) -> list:
    """A sort key that reads the digit runs of a name as numbers: part-2 before part-10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _episode_back(paths: Sequence[Path], i: int, episode: int, earlier: int, last: int) -> str:
    """The error of shard `i` holding `episode` again after shard `earlier` held it (`last`: the
    episode the shard before `i` ends with), naming the shards in between, and, when the names
    carry numbers that are not zero-padded (part-10 sorts before part-2 as strings), the name
    order and zero-padding."""
    root = os.path.commonpath([str(p.parent) for p in paths])
    names = [os.path.relpath(p, root) for p in paths]
    between = names[earlier + 1:i]
    shown = ", ".join(between[:3]) + (f" and {len(between) - 3} more" if len(between) > 3 else "")
    head = f"{paths[i]}, column 'episode': episode {episode} also appears in the earlier shard {names[earlier]}"
    head += (f", with {len(between)} shard(s) in between ({shown})" if between
             else f", which ends with episode {last}")
    order = sorted(range(len(names)), key=lambda k: _natural(names[k]))
    if order == list(range(len(names))):
        return f"{head}; fix: keep each episode's rows contiguous, in shard order"
    k = next(k for k in range(len(names) - 1) if _natural(names[k]) > _natural(names[k + 1]))
    width = max(5, *(len(t) for t in re.findall(r"\d+", names[k + 1])))
    padded = re.sub(r"\d+", lambda m: m.group().zfill(width), names[k + 1])
    return (f"{head}; the shards are read in name order, sorted as strings, and the numbers in "
            f"their names are not zero-padded ({names[k]} sorts before {names[k + 1]}); fix: "
            f"zero-pad the numbers ({names[k + 1]} -> {padded}), or keep each episode's rows "
            "contiguous, in shard order")


def place(paths: Sequence[Path], out: Path) -> list[str]:
    """Hard-link (or copy, across file systems) the shards into `out` as shard-00000.parquet, ..."""
    from pipeline.io import hard_link

    names = [SHARD_NAME.format(i) for i in range(len(paths))]
    for path, name in zip(paths, names, strict=True):
        hard_link(path, out / name)
    return names


def entry_shards(entry) -> list[Path]:
    """The shard files of a cache entry, in order."""
    return [entry.file(n) for n in sorted(entry.files()) if n.startswith("shard-")]


# ---------------------------------------------------------------------------------------------
# Reading in chunks
# ---------------------------------------------------------------------------------------------


def batches(paths: Sequence[Path], columns: Sequence[str], rows: int = BATCH_ROWS) -> Iterator[pa.Table]:
    """Tables of at most `rows` rows with `columns`, shard after shard, in order."""
    for path in paths:
        pfile = pq.ParquetFile(path)
        for batch in pfile.iter_batches(batch_size=rows, columns=list(columns), use_threads=False):
            yield pa.Table.from_batches([batch])


def episode_column(paths: Sequence[Path]) -> np.ndarray:
    """The episode number of every row, read from the shards' episode column alone."""
    parts = [pq.read_table(p, columns=["episode"]).column("episode").to_numpy() for p in paths]
    return np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)


def learner_chunks(paths: Sequence[Path], episodes=None,
                   rows: int = BATCH_ROWS) -> Callable[[], Iterator[tuple]]:
    """A source for ``LWLSPI.fit_chunks``: each call reads the shards again, yielding
    (y, u, y_next, j, terminal, None) per batch, only the rows of `episodes` (None: all)."""
    keep = None if episodes is None else np.asarray(episodes, dtype=np.int64)

    def source() -> Iterator[tuple]:
        columns = LEARNER + (("episode",) if keep is not None else ())
        for t in batches(paths, columns, rows):
            arrays = [column_numpy(t, c) for c in LEARNER]
            if keep is not None:
                sel = np.isin(column_numpy(t, "episode"), keep)
                if not sel.any():
                    continue
                arrays = [a[sel] for a in arrays]
            yield (*arrays, None)

    return source


# ---------------------------------------------------------------------------------------------
# Noise in two passes
# ---------------------------------------------------------------------------------------------


def column_variance(paths: Sequence[Path]) -> tuple[np.ndarray, float, int]:
    """Population variance (ddof 0) of each observation dimension and of the cost over all
    shards, batch by batch: (var_y (R,), var_j, N). Batches are merged as in Chan et al.:
    M2 = M2_a + M2_b + d^2 n_a n_b / n, d = mean_b - mean_a."""
    n, mean, m2 = 0, None, None
    for t in batches(paths, ("observation", "cost")):
        x = np.column_stack([column_numpy(t, "observation"), column_numpy(t, "cost")])
        nb = x.shape[0]
        if not nb:
            continue
        mb = x.mean(axis=0)
        m2b = ((x - mb) ** 2).sum(axis=0)
        if mean is None:
            n, mean, m2 = nb, mb, m2b
            continue
        d = mb - mean
        total = n + nb
        mean = mean + d * nb / total
        m2 = m2 + m2b + d**2 * n * nb / total
        n = total
    if mean is None:
        return np.zeros(0), 0.0, 0
    var = m2 / n
    return var[:-1], float(var[-1]), n


def noisy_shards(paths: Sequence[Path], out: Path, level: float, rng: np.random.Generator,
                 on: Sequence[str], noise_doc: dict) -> list[str]:
    """Each shard with sensor noise (pipeline.data.noise's law), written to `out` under the
    same shard names; metadata gets ``noise = noise_doc``.

    sigma_y,i = sqrt(level Var(y_i)), sigma_j = sqrt(level Var(j)), the variances over all
    shards (first pass). Per shard (second pass), one draw per distinct reading, then one per
    transition for j; a reading shared across a shard boundary (the last next_observation of
    one shard = the first observation of the next, same episode) keeps its first draw."""
    from pipeline.data.noise import check_level, check_on, reading_positions

    level, on = check_level(level), check_on(on)
    sigma_y = sigma_j = None
    if level > 0:
        var_y, var_j, _ = column_variance(paths)
        sigma_y, sigma_j = np.sqrt(level * var_y), float(np.sqrt(level * var_j))
    carry = None  # (episode, reading, its noise) of the last next_observation so far
    names = []
    for i, path in enumerate(paths):
        ds = read_dataset(path)
        tr = ds.transitions()
        n = len(tr)
        if level > 0 and n:
            y = np.asarray(tr.observation, dtype=np.float64)
            y_next = np.asarray(tr.next_observation, dtype=np.float64)
            pos_obs, pos_next, n_readings = reading_positions(tr)
            # y~_m = y_m + e_m, one draw per distinct reading m;  j~_n = j_n + e_n
            e = rng.standard_normal((n_readings, y.shape[1])) * sigma_y
            e_j = rng.standard_normal(n) * sigma_j
            if carry is not None and tr.episode[0] == carry[0] and np.array_equal(y[0], carry[1]):
                e[pos_obs[0]] = carry[2]
            carry = (tr.episode[-1], y_next[-1].copy(), e[pos_next[-1]].copy())
            noisy = {}
            if "y" in on:
                noisy["observation"], noisy["next_observation"] = y + e[pos_obs], y_next + e[pos_next]
            if "j" in on:
                noisy["cost"] = np.asarray(tr.cost, dtype=np.float64) + e_j
            tr = tr.replace(**noisy)
        name = SHARD_NAME.format(i)
        write_dataset(out / name, tr, dict(ds.metadata, noise=noise_doc))
        names.append(name)
        del ds, tr
    return names


__all__ = ["BATCH_ROWS", "SHARD_NAME", "batches", "column_variance", "entry_shards", "episode_column",
           "inspect", "is_sharded", "learner_chunks", "noisy_shards", "place", "shard_paths", "validate"]
