"""The dataset format: one Parquet file of transitions, one row per sample.

A dataset is what a learner reads. Each row is one transition
(y_n, u_n, j_n, y_n+1) of Sec. III of the paper, with its episode, step, time and the
two end-of-episode flags. The true state of a simulator is kept next to it as a
diagnostic: it is marked so in the schema, and no learner reads it.

    import polars as pl
    df = pl.read_parquet("datasets/pendulum/<key16>.parquet")   # as a pipeline run exports it
    print(df.head())

Columns (N rows, R = n_obs, Q = n_act, P = n_state):

    episode           int64                      episode index, episodes in order
    step              int64                      sample index within the episode, from 0
    time              float64                    seconds at the start of the sample
    observation       fixed_size_list<f64>[R]    y_n
    action            fixed_size_list<f64>[Q]    u_n (exact: the command that was sent)
    cost              float64                    j_n, the instantaneous cost
    next_observation  fixed_size_list<f64>[R]    y_n+1
    terminated        bool                       the transition ends in a terminal state
    truncated         bool                       the episode was cut after this row (not terminal)
    state             fixed_size_list<f64>[P]    diagnostics only (optional)
    next_state        fixed_size_list<f64>[P]    diagnostics only (optional)

The key-value metadata is one JSON document under the schema-metadata key
``lwlspi.dataset`` (see ``docs/datasets.md`` for every key).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, is_dataclass
from importlib import metadata as _importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.io import atomic_write
from sims.transitions import Transitions

FORMAT_NAME = "lwlspi-transitions"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
METADATA_KEY = b"lwlspi.dataset"

# Fixed writer settings, so the same transitions give the same bytes.
_COMPRESSION = "zstd"
_COMPRESSION_LEVEL = 3
_ROW_GROUP_SIZE = 1 << 16

# (column, kind, role, description); kind is "int", "float", "bool" or a vector width key.
_COLUMNS: tuple[tuple[str, str, str, str], ...] = (
    ("episode", "int", "index", "episode index, episodes in order"),
    ("step", "int", "index", "sample index within the episode, from 0"),
    ("time", "float", "index", "seconds at the start of the sample"),
    ("observation", "n_obs", "learner", "observation y_n"),
    ("action", "n_act", "learner", "command u_n, exact"),
    ("cost", "float", "learner", "instantaneous cost j_n"),
    ("next_observation", "n_obs", "learner", "observation y_n+1"),
    ("terminated", "bool", "learner", "the transition ends in a terminal state"),
    ("truncated", "bool", "index", "the episode was cut after this row; not terminal"),
    ("state", "n_state", "diagnostic", "true state x_n; diagnostics only, no learner reads it"),
    ("next_state", "n_state", "diagnostic", "true state x_n+1; diagnostics only, no learner reads it"),
)
REQUIRED_COLUMNS = tuple(name for name, _, role, _ in _COLUMNS if role != "diagnostic")
DIAGNOSTIC_COLUMNS = ("state", "next_state")


class DatasetError(ValueError):
    """A dataset file or its content is not valid; the message names the file, column and fix."""


class DatasetWarning(UserWarning):
    """A dataset was read with assumptions (e.g. a plain Parquet file without our metadata)."""


# |values| above this are refused: their squares (and the features built from them) overflow
# float64 (max 1.8e308). No sensor reading, command or cost comes near it.
VALUE_LIMIT = 1e150


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def package_versions() -> dict[str, str]:
    """Versions of the packages that wrote a dataset (numpy, polars, pyarrow, lwlspi)."""
    versions = {"numpy": np.__version__, "polars": pl.__version__, "pyarrow": pa.__version__}
    try:
        versions["lwlspi"] = _importlib_metadata.version("lwlspi")
    except _importlib_metadata.PackageNotFoundError:
        versions["lwlspi"] = "unknown"
    return versions


def _jsonable(value: Any) -> Any:
    """Plain JSON values from numpy arrays, numpy scalars, dataclasses and paths."""
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        value = float(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"metadata value {value!r} of type {type(value).__name__} is not JSON-serialisable")


def _default_units(prefix: str, width: int) -> list[dict[str, str]]:
    return [{"name": f"{prefix}{i}", "unit": ""} for i in range(width)]


def system_units(system: Any) -> dict[str, Any] | None:
    """Names and units of a sims system's y, u and x from its ``obs_names`` / ``obs_units``
    (etc.) attributes, or None if `system` ({"name", "params"}) is not a sims system."""
    if not isinstance(system, Mapping):
        return None
    try:
        import sims

        env = sims.make_system(str(system.get("name")), **dict(system.get("params") or {}))
    except (TypeError, ValueError):
        return None

    def pairs(prefix: str) -> list[dict[str, str]] | None:
        names, units = getattr(env, f"{prefix}_names", None), getattr(env, f"{prefix}_units", None)
        if names is None or units is None:
            return None
        return [{"name": str(n), "unit": str(u)} for n, u in zip(names, units, strict=True)]

    return {"observation": pairs("obs"), "action": pairs("act"), "state": pairs("state"),
            "cost": {"name": "j", "unit": ""}}


def _step_back(episode: np.ndarray, step: np.ndarray) -> str | None:
    """The first row whose step does not increase within its episode, said as a phrase; None if none."""
    back = np.flatnonzero((episode[1:] == episode[:-1]) & (np.diff(step) <= 0))
    if not back.size:
        return None
    r = int(back[0]) + 1
    return f"row {r}: step {int(step[r])} follows step {int(step[r - 1])} within episode {int(episode[r])}"


def _split_episode(episode: np.ndarray) -> str | None:
    """The first row that starts a second block of rows of an episode, said as a phrase; None if
    the rows of every episode are contiguous."""
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]]) if episode.size else episode
    _, first = np.unique(episode[starts], return_index=True)
    again = np.setdiff1d(np.arange(starts.size), first)
    if not again.size:
        return None
    r = int(starts[again[0]])
    return f"row {r} starts episode {int(episode[r])} again after other episodes' rows"


SPLIT_EPISODE = ("an episode is split over several blocks of rows; the rows of each episode must be "
                 "contiguous and in step order")


def _check_transitions(transitions: Transitions, where: str) -> tuple[int, int, int]:
    """Shapes of a Transitions; raises DatasetError naming the field and what was found."""
    if not isinstance(transitions, Transitions):
        raise DatasetError(f"{where}: expected a sims.Transitions, got {type(transitions).__name__}")
    n = len(transitions)
    for name in ("episode", "step", "time", "cost", "terminated", "truncated"):
        a = np.asarray(getattr(transitions, name))
        if a.shape != (n,):
            raise DatasetError(f"{where}: field {name!r} must have shape ({n},), found {a.shape}")
    widths = {}
    for name, key in (("observation", "n_obs"), ("next_observation", "n_obs"), ("action", "n_act"),
                      ("state", "n_state"), ("next_state", "n_state")):
        a = np.asarray(getattr(transitions, name))
        if a.ndim != 2 or a.shape[0] != n:
            raise DatasetError(f"{where}: field {name!r} must have shape ({n}, width), found {a.shape}")
        if widths.setdefault(key, a.shape[1]) != a.shape[1]:
            raise DatasetError(f"{where}: field {name!r} has width {a.shape[1]}, expected {widths[key]}")
    split = _split_episode(np.asarray(transitions.episode))
    if split:  # the reader refuses such a file (_check_table): it is never written
        raise DatasetError(f"{where}: {SPLIT_EPISODE} ({split}); fix: sort the rows by (episode, "
                           "step), e.g. order = np.lexsort((step, episode)) and index every array "
                           "with it")
    back = _step_back(np.asarray(transitions.episode), np.asarray(transitions.step))
    if back:
        raise DatasetError(f"{where}: {back}; fix: the steps of an episode must increase (sort "
                           "the rows by (episode, step), each episode under its own id)")
    for name in ("time", "observation", "action", "cost", "next_observation", "state", "next_state"):
        a = np.asarray(getattr(transitions, name), dtype=np.float64)
        if not np.all(np.isfinite(a)):
            row = int(np.argwhere(~np.isfinite(a.reshape(n, -1)))[0, 0])
            raise DatasetError(f"{where}: field {name!r} holds NaN or inf (first at row {row}); "
                               "fix: drop or repair those rows before writing")
        if a.size and np.max(np.abs(a)) > VALUE_LIMIT:
            row = int(np.argwhere(np.abs(a.reshape(n, -1)) > VALUE_LIMIT)[0, 0])
            raise DatasetError(f"{where}: field {name!r} holds values beyond +-{VALUE_LIMIT:g} (first "
                               f"at row {row}), which overflow float64 once squared; fix: drop those "
                               "rows or rescale the signal")
    return widths["n_obs"], widths["n_act"], widths["n_state"]


def _vector_array(a: np.ndarray) -> pa.FixedSizeListArray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), type=pa.float64()), a.shape[1])


def _arrow_table(transitions: Transitions, meta: dict[str, Any]) -> pa.Table:
    widths = {"n_obs": meta["n_obs"], "n_act": meta["n_act"], "n_state": meta["n_state"]}
    arrays, schema_fields = [], []
    for name, kind, role, description in _COLUMNS:
        if role == "diagnostic" and widths["n_state"] == 0:
            continue  # no hidden state recorded (e.g. a robot log): the diagnostics are left out
        value = np.asarray(getattr(transitions, name))
        if kind == "int":
            arr = pa.array(value.astype(np.int64), type=pa.int64())
        elif kind == "float":
            arr = pa.array(value.astype(np.float64), type=pa.float64())
        elif kind == "bool":
            arr = pa.array(value.astype(bool), type=pa.bool_())
        else:
            arr = _vector_array(value)
        field_meta = {b"lwlspi.role": role.encode(), b"description": description.encode()}
        schema_fields.append(pa.field(name, arr.type, nullable=False, metadata=field_meta))
        arrays.append(arr)
    text = json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False)
    schema = pa.schema(schema_fields, metadata={METADATA_KEY: text.encode()})
    return pa.Table.from_arrays(arrays, schema=schema)


def _check_time_step(transitions: Transitions, sample_period) -> None:
    """Warn when the time column's step (median over consecutive steps) is not sample_period:
    the learner's discount is taken from sample_period, the time column is only recorded."""
    episode, step = np.asarray(transitions.episode), np.asarray(transitions.step)
    time = np.asarray(transitions.time, dtype=np.float64)
    next_step = (episode[1:] == episode[:-1]) & (np.diff(step) == 1)
    try:
        period = float(sample_period)
    except (TypeError, ValueError):
        return  # refused with its own message when the file is read
    if not next_step.any() or not (np.isfinite(period) and period > 0):
        return
    dt = float(np.median(np.diff(time)[next_step]))
    if not abs(dt - period) <= 1e-3 * period:
        warnings.warn(f"write_dataset: the time column steps by {dt:g} s per sample but the metadata's "
                      f"sample_period is {period:g} s; the learner discounts by sample_period, so "
                      "check it (dataset_from_arrays: pass dt=sample_period, or time=...)",
                      DatasetWarning, stacklevel=3)


def build_metadata(transitions: Transitions, metadata: Mapping[str, Any] | None) -> dict[str, Any]:
    """The full metadata document written with `transitions`.

    The caller's keys are kept (``system``, ``sample_period``, ``control_period``,
    ``action_bounds``, ``units``, ``seed`` and any extra such as ``noise``); the format,
    shapes, counts and package versions are filled in here and override the caller's.
    """
    n_obs, n_act, n_state = _check_transitions(transitions, "write_dataset")
    if metadata is not None and not isinstance(metadata, Mapping):
        raise DatasetError(f"write_dataset: metadata must be a mapping of keys, found a "
                           f"{type(metadata).__name__} ({metadata!r:.60}); fix: pass a dict such as "
                           "{'sample_period': 0.05, 'action_bounds': {'low': [...], 'high': [...]}} "
                           "(a dataset's own: ds.metadata)")
    meta = _jsonable(dict(metadata or {}))
    system = meta.get("system", {"name": "unknown", "params": {}})
    if isinstance(system, str):
        system = {"name": system, "params": {}}
    meta["system"] = system
    if "sample_period" not in meta:
        raise DatasetError("write_dataset: metadata needs 'sample_period' (seconds per sample); "
                           "fix: pass metadata={'sample_period': system.dt, ...}")
    meta.setdefault("control_period", meta["sample_period"])
    _check_time_step(transitions, meta["sample_period"])
    extra = meta["action_bounds"] if isinstance(meta.get("action_bounds"), dict) else {}
    meta["action_bounds"] = {**extra, **_action_bounds((metadata or {}).get("action_bounds"), n_act)}
    units = meta.setdefault("units", {})
    if not isinstance(units, dict):
        raise DatasetError(f"write_dataset: metadata 'units' must be a mapping {{'observation': [...], "
                           f"'action': [...], 'cost': {{...}}}}, found {units!r}; fix: give per-dimension "
                           "names and units, e.g. {'action': [{'name': 'tau', 'unit': 'N m'}]}, or leave "
                           "'units' out for the defaults")
    known = system_units(system) or {}
    for key, prefix, width in (("observation", "y", n_obs), ("action", "u", n_act),
                               ("state", "x", n_state)):
        if key == "state" and not n_state:
            continue
        from_system = known.get(key)
        units.setdefault(key, from_system if from_system and len(from_system) == width
                         else _default_units(prefix, width))
    units.setdefault("cost", {"name": "j", "unit": ""})
    for key, width in (("observation", n_obs), ("action", n_act)):
        entries = units[key]
        if not isinstance(entries, list) or not all(isinstance(e, dict) and "name" in e for e in entries):
            raise DatasetError(f"write_dataset: metadata 'units.{key}' must be a list of {width} "
                               f"{{'name': ..., 'unit': ...}} entries, found {entries!r}; fix: give one "
                               "name and unit per column entry, or leave it out for the defaults")
        if len(entries) != width:
            raise DatasetError(f"write_dataset: metadata 'units.{key}' has {len(entries)} "
                               f"entries, expected {width} (one per column entry)")
    meta.setdefault("seed", None)
    n = len(transitions)
    meta.update(
        format=FORMAT_NAME,
        version=FORMAT_VERSION,
        n_obs=n_obs,
        n_act=n_act,
        n_state=n_state,
        n_rows=n,
        n_episodes=int(np.unique(np.asarray(transitions.episode)).size),
        diagnostic_columns=list(DIAGNOSTIC_COLUMNS) if n_state else [],
        versions=package_versions(),
    )
    _check_metadata_values("write_dataset", meta)  # what a reader refuses is never written
    return meta


_BOUNDS_FIX = ("fix: pass action_bounds={'low': [...], 'high': [...]} (or the pair (low, high) that "
               "Dataset.action_bounds returns), one finite number per action dimension, e.g. the "
               "system's u_min and u_max")


def _action_bounds(given: Any, n_act: int) -> dict[str, list[float]]:
    """The metadata's ``{"low": [n_act floats], "high": [...]}`` from the caller's action_bounds:
    that mapping, or the pair (low, high) that `Dataset.action_bounds` returns (a round trip);
    anything else is a DatasetError naming the key."""
    if given is None:
        raise DatasetError("write_dataset: metadata needs 'action_bounds' = {'low': [...], 'high': [...]} "
                           f"with {n_act} entries each; fix: pass the system's u_min and u_max")
    if not isinstance(given, Mapping) and isinstance(given, (list, tuple)) and len(given) == 2:
        given = {"low": given[0], "high": given[1]}
    if not isinstance(given, Mapping) or "low" not in given or "high" not in given:
        raise DatasetError(f"write_dataset: metadata 'action_bounds' must be {{'low': [...], 'high': "
                           f"[...]}} or a pair (low, high), found {given!r}; {_BOUNDS_FIX}")
    bounds = {}
    for key in ("low", "high"):
        v = _jsonable(given[key])  # NaN is None here, inf a string: both refused below
        v = v if isinstance(v, list) else [v]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise DatasetError(f"write_dataset: metadata 'action_bounds.{key}' must hold {n_act} finite "
                               f"number{'s' if n_act > 1 else ''}, found {given[key]!r}; {_BOUNDS_FIX}")
        if len(v) != n_act:
            raise DatasetError(f"write_dataset: metadata 'action_bounds.{key}' must have {n_act} "
                               f"entries (one per action dimension), found {given[key]!r}; {_BOUNDS_FIX}")
        bounds[key] = [float(x) for x in v]
    return bounds


def write_dataset(path: str | os.PathLike, transitions: Transitions,
                  metadata: Mapping[str, Any] | None = None) -> Path:
    """Write `transitions` to one Parquet file at `path`, atomically; return the path.

    The file is written to a temporary file in the same folder and renamed over `path`,
    so a reader never sees half a file. The compression, row-group size and metadata are
    fixed and hold no timestamps: the same transitions and metadata give identical bytes.

    metadata : mapping with at least ``sample_period`` (s) and ``action_bounds``
        (``{"low": [...], "high": [...]}``); usually also ``system`` (``{"name", "params"}``),
        ``control_period``, ``units`` and ``seed``. See `build_metadata`.
    """
    path = Path(path)
    meta = build_metadata(transitions, metadata)
    table = _arrow_table(transitions, meta)

    def write(sink) -> None:
        pq.write_table(table, sink, compression=_COMPRESSION, compression_level=_COMPRESSION_LEVEL,
                       row_group_size=_ROW_GROUP_SIZE, use_dictionary=False, write_statistics=True)

    return atomic_write(path, write)


def _integer_ids(name: str, values) -> np.ndarray:
    """Episode ids or steps as int64; a non-integral, non-numeric or out-of-range id is refused
    (a cast would truncate 0.2 and 0.7 into one episode, or wrap 2**63 + 1 around)."""
    a = np.asarray(values)
    fix = (f"fix: pass integer {'episode ids' if name == 'episode' else name + 's'} (labels of "
           "another type: np.unique(labels, return_inverse=True)[1] numbers them)")
    if a.dtype.kind not in "iub" and not (a.dtype.kind == "f" and np.all(np.isfinite(a))
                                          and np.all(a == np.round(a))):
        raise DatasetError(f"dataset_from_arrays: {name} must hold integers, got dtype {a.dtype} "
                           f"(e.g. {a.reshape(-1)[:3].tolist()}); {fix}")
    limits = np.iinfo(np.int64)
    for v in (np.max(a), np.min(a)) if a.size and a.dtype.kind in "uf" else ():
        if not limits.min <= v <= limits.max:
            raise DatasetError(f"dataset_from_arrays: {name} {v} is beyond int64; {fix}")
    return a.astype(np.int64)


def dataset_from_arrays(y, u, y_next, j, *, terminal=None, truncated=None, episode=None,
                        step=None, time=None, dt: float = 1.0, state=None,
                        next_state=None) -> Transitions:
    """Transitions from a user's own arrays, ready for `write_dataset`.

    y, y_next : array_like of shape (N, R); shape (N,) is N observations of one dimension
    u : array_like of shape (N, Q); shape (N,) likewise
    j : array_like of shape (N,)
    terminal : array_like of shape (N,), bool; default all False
    episode : array_like of shape (N,), integers (integral floats are accepted; other values
        are refused); default one episode (all 0)
    step : default the sample index within each episode
    truncated : default True at the last row of each episode that is not terminal
    time : default ``step * dt``; dt in seconds, > 0 (write_dataset warns when the time
        column's step disagrees with the metadata's sample_period)
    state, next_state : array_like of shape (N, P); default none recorded (P = 0)
    """
    y = np.asarray(y, dtype=np.float64)
    y = y[:, None] if y.ndim == 1 else y  # (N,): N observations of one dimension, as for u
    n = y.shape[0]
    if not (np.isfinite(dt) and dt > 0):
        raise DatasetError(f"dataset_from_arrays: dt must be a positive number of seconds, got {dt!r}; "
                           "fix: pass the sample period, e.g. dt=0.05")

    def _vec(name, a, width=None):
        a = np.asarray(a, dtype=np.float64)
        if a.ndim == 1 and n > 1 and a.shape[0] == n:
            a = a[:, None]
        if a.ndim != 2 or a.shape[0] != n or (width is not None and a.shape[1] != width):
            want = f"({n}, {width if width is not None else 'width'})"
            raise DatasetError(f"dataset_from_arrays: {name} must have shape {want}, found {a.shape}")
        return a

    u = _vec("u", u)
    y_next = _vec("y_next", y_next, y.shape[1])
    j = np.asarray(j, dtype=np.float64).reshape(-1)
    if j.shape != (n,):
        raise DatasetError(f"dataset_from_arrays: j must have shape ({n},), found {j.shape}")
    episode = np.zeros(n, np.int64) if episode is None else _integer_ids("episode", episode)
    if episode.shape != (n,):
        raise DatasetError(f"dataset_from_arrays: episode must have shape ({n},), found {episode.shape}")
    starts = np.r_[True, episode[1:] != episode[:-1]] if n else np.zeros(0, bool)
    if step is None:
        first = np.maximum.accumulate(np.where(starts, np.arange(n), 0)) if n else starts
        step = np.arange(n) - first
    step = _integer_ids("step", step)
    terminal = np.zeros(n, bool) if terminal is None else np.asarray(terminal, dtype=bool)
    if truncated is None:
        last = np.r_[episode[1:] != episode[:-1], True] if n else np.zeros(0, bool)
        truncated = last & ~terminal
    truncated = np.asarray(truncated, dtype=bool)
    time = step * float(dt) if time is None else np.asarray(time, dtype=np.float64)
    if state is None:
        state = np.empty((n, 0))
        next_state = np.empty((n, 0))
    else:
        state = _vec("state", state)
        next_state = _vec("next_state", next_state, state.shape[1])
    transitions = Transitions(
        episode=episode, step=step, time=np.asarray(time, np.float64), state=state,
        observation=y, action=u, cost=j, next_state=next_state, next_observation=y_next,
        terminated=terminal, truncated=truncated,
    )
    _check_transitions(transitions, "dataset_from_arrays")
    return transitions


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dataset:
    """A dataset read from a file: the polars frame, its metadata and the learner's arrays."""

    path: Path
    frame: pl.DataFrame
    metadata: dict[str, Any]
    _table: pa.Table = field(repr=False)

    @property
    def n_obs(self) -> int:
        return int(self.metadata["n_obs"])

    @property
    def n_act(self) -> int:
        return int(self.metadata["n_act"])

    @property
    def n_state(self) -> int:
        return int(self.metadata["n_state"])

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(u_min, u_max), each an ndarray of shape (Q,)."""
        b = self.metadata["action_bounds"]
        return np.asarray(b["low"], dtype=np.float64), np.asarray(b["high"], dtype=np.float64)

    def __len__(self) -> int:
        return self._table.num_rows

    def _column(self, name: str) -> np.ndarray:
        return column_numpy(self._table, name)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(y, u, y_next, j, terminal), exactly the arguments of ``LWLSPI.fit``.

        y, y_next : (N, R); u : (N, Q); j : (N,); terminal : (N,) bool = ``terminated``.
        Truncated rows are not terminal: the episode was only cut by a time limit.
        """
        return (self._column("observation"), self._column("action"),
                self._column("next_observation"), self._column("cost"),
                self._column("terminated"))

    def transitions(self) -> Transitions:
        """The rows as a `sims.Transitions` (state of width 0 when none was recorded)."""
        n = len(self)
        has_state = "state" in self._table.column_names
        state = self._column("state") if has_state else np.empty((n, 0))
        next_state = self._column("next_state") if has_state else np.empty((n, 0))
        return Transitions(
            episode=self._column("episode"), step=self._column("step"), time=self._column("time"),
            state=state, observation=self._column("observation"), action=self._column("action"),
            cost=self._column("cost"), next_state=next_state,
            next_observation=self._column("next_observation"),
            terminated=self._column("terminated"), truncated=self._column("truncated"),
        )


def column_numpy(table: pa.Table, name: str) -> np.ndarray:
    """One column of a dataset table as numpy: vectors (N, width) float64, booleans, int64, else float64."""
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        width = table.schema.field(name).type.list_size if pa.types.is_fixed_size_list(col.type) else None
        values = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
        width = width if width is not None else (values.size // max(len(col), 1))
        return values.reshape(len(col), width)
    if pa.types.is_boolean(col.type):
        return col.to_numpy(zero_copy_only=False).astype(bool)
    if pa.types.is_integer(col.type):
        return col.to_numpy(zero_copy_only=False).astype(np.int64, copy=False)
    return col.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)


def _fail(path: Path | str, column: str | None, problem: str, fix: str) -> DatasetError:
    where = f"{path}" + (f", column {column!r}" if column else "")
    return DatasetError(f"{where}: {problem}; fix: {fix}")


_REGENERATE = "regenerate the file with pipeline.data.dataset.write_dataset"
PARQUET_MAGIC = b"PAR1"  # the first (and last) 4 bytes of every Parquet file


def parquet_error(path: Path, exc: BaseException, fix: str) -> DatasetError:
    """The DatasetError of a file pyarrow cannot open: not a Parquet file at all (it does not start
    with the magic bytes PAR1: e.g. a CSV or .npz renamed), else truncated or corrupt (`fix`)."""
    try:
        with open(path, "rb") as stream:
            head = stream.read(len(PARQUET_MAGIC))
    except OSError:
        head = PARQUET_MAGIC  # unreadable: pyarrow's own error says why
    if head != PARQUET_MAGIC:
        what = "the file is empty" if not head else f"it starts with {head!r}, not {PARQUET_MAGIC!r}"
        return _fail(path, None, f"not a Parquet file ({what}; e.g. a CSV or .npz file renamed to "
                     ".parquet)", "convert your data with pipeline.data.dataset.dataset_from_arrays and "
                     "write_dataset (docs/datasets.md), or point at the Parquet file")
    return _fail(path, None, f"not a readable Parquet file, it is truncated or corrupt "
                 f"({' '.join(str(exc).split())})", fix)


def read_metadata(path: Path, schema: pa.Schema) -> dict[str, Any]:
    """The lwlspi.dataset metadata of a Parquet schema, parsed; DatasetError naming `path` if it
    is missing or not a JSON object."""
    raw = (schema.metadata or {}).get(METADATA_KEY)
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise _fail(path, None, f"the '{METADATA_KEY.decode()}' metadata is not valid JSON ({exc})",
                    _REGENERATE) from None
    if not isinstance(meta, dict):
        raise _fail(path, None, f"the '{METADATA_KEY.decode()}' metadata is a JSON "
                    f"{type(meta).__name__}, expected an object ({{\"format\": ..., ...}})", _REGENERATE)
    if meta.get("format") != FORMAT_NAME:
        raise _fail(path, None, f"metadata format is {meta.get('format')!r}, expected {FORMAT_NAME!r}",
                    _REGENERATE)
    if meta.get("version") not in SUPPORTED_VERSIONS:
        raise _fail(path, None, f"unknown format version {meta.get('version')!r} (this reader knows "
                    f"{list(SUPPORTED_VERSIONS)})", "upgrade lwlspi, or regenerate the file with "
                    "this version's write_dataset")
    for key in ("n_obs", "n_act", "action_bounds", "sample_period"):
        if key not in meta:
            raise _fail(path, None, f"metadata key {key!r} is missing", _REGENERATE)
    meta.setdefault("n_state", 0)
    _check_metadata_values(path, meta)
    return meta


def _check_metadata_values(path: Path | str, meta: dict[str, Any]) -> None:
    """Types and ranges of the metadata keys the readers rely on (`path`: the file, or the
    function that writes it)."""
    for key in ("n_obs", "n_act", "n_state", "n_rows", "n_episodes"):
        if key not in meta:
            continue
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0 or (key in ("n_obs", "n_act") and v < 1):
            raise _fail(path, None, f"metadata {key!r} must be a {'positive' if key in ('n_obs', 'n_act') else 'non-negative'} "
                        f"integer, found {v!r}", f"set {key} to the column width or count, or {_REGENERATE}")
    for key in ("sample_period", "control_period"):
        if key not in meta or (key == "control_period" and meta[key] is None):
            continue
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise _fail(path, None, f"metadata {key!r} must be a positive number of seconds, found "
                        f"{v!r}", f"set {key} to the seconds per sample (e.g. 0.025 for 40 Hz)")
    bounds = meta["action_bounds"]
    if not isinstance(bounds, dict) or "low" not in bounds or "high" not in bounds:
        raise _fail(path, None, f"metadata 'action_bounds' must be {{\"low\": [...], \"high\": [...]}}, "
                    f"found {bounds!r}", "give the command limits, one per action dimension")
    arrays = {}
    for key in ("low", "high"):
        v = bounds[key]
        v = v if isinstance(v, list) else [v]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise _fail(path, None, f"metadata 'action_bounds.{key}' must hold finite numbers, found "
                        f"{bounds[key]!r}", "give the command limits, one finite number per action dimension")
        arrays[key] = np.asarray(v, dtype=np.float64)
    if arrays["low"].shape == arrays["high"].shape and np.any(arrays["low"] > arrays["high"]):
        i = int(np.flatnonzero(arrays["low"] > arrays["high"])[0])
        raise _fail(path, None, f"metadata action_bounds.low[{i}] = {arrays['low'][i]} is above high[{i}] "
                    f"= {arrays['high'][i]}", "swap or correct the bounds")


def _plain_parquet(path: Path, table: pa.Table) -> tuple[pa.Table, dict[str, Any]]:
    """A Parquet file with the documented columns but no metadata: the defaults it implies.

    Returns the table with the missing index columns filled in and the metadata; warns once
    (DatasetWarning) with what was assumed.
    """
    present = set(table.column_names)
    needed = [c for c in ("observation", "action", "cost", "next_observation") if c not in present]
    if needed:
        raise _fail(path, needed[0], f"no '{METADATA_KEY.decode()}' metadata and no {needed[0]!r} column, "
                    "so this is neither an LWLSPI dataset nor a plain transitions table",
                    "write it with pipeline.data.dataset.write_dataset (your own arrays: "
                    "dataset_from_arrays, then write_dataset), or give the columns observation, action, "
                    "cost, next_observation (docs/datasets.md)")
    n = table.num_rows
    if n == 0:
        raise _fail(path, None, "holds no rows (no transitions)", "write the transitions into it, or "
                    "point at the file that has them")

    def width(name: str) -> int:
        typ = table.schema.field(name).type
        if pa.types.is_fixed_size_list(typ):
            return typ.list_size
        if (pa.types.is_list(typ) or pa.types.is_large_list(typ)) and n:
            first = table.column(name).combine_chunks()[0]
            return len(first) if first.is_valid else 0
        if pa.types.is_floating(typ) or pa.types.is_integer(typ):
            return -1  # a scalar column: one dimension, as a list of one
        raise _fail(path, name, f"expected a list column of floats per row, found {typ}",
                    "store one list of float64 per row")

    def as_list(name: str) -> None:
        nonlocal table
        if width(name) == -1:
            col = table.column(name).combine_chunks().cast(pa.float64())
            table = table.set_column(table.column_names.index(name), name,
                                     pa.FixedSizeListArray.from_arrays(col, 1))

    for name in ("observation", "action", "next_observation"):
        as_list(name)
    n_obs, n_act = width("observation"), width("action")
    assumed = []
    episode_ok = "episode" in present and pa.types.is_integer(table.schema.field("episode").type) \
        and table.column("episode").null_count == 0
    if "episode" not in present:
        episode = np.zeros(n, np.int64)
        table = table.append_column("episode", pa.array(episode))
        assumed.append("one episode (no 'episode' column)")
    else:
        episode = column_numpy(table, "episode") if episode_ok else np.zeros(n, np.int64)
    starts = np.r_[True, episode[1:] != episode[:-1]] if n else np.zeros(0, bool)
    if "step" not in present:
        first = np.maximum.accumulate(np.where(starts, np.arange(n), 0)) if n else starts
        table = table.append_column("step", pa.array((np.arange(n) - first).astype(np.int64)))
        assumed.append("steps counted within each episode")
    step = column_numpy(table, "step") if pa.types.is_integer(table.schema.field("step").type) \
        else np.zeros(n, np.int64)
    sample_period = 1.0
    if "time" in present and (pa.types.is_floating(table.schema.field("time").type)
                              or pa.types.is_integer(table.schema.field("time").type)) \
            and table.column("time").null_count == 0:
        t = column_numpy(table, "time")
        d = np.diff(t)[(~starts[1:]) & np.isfinite(np.diff(t))] if n > 1 else np.zeros(0)
        d = d[d > 0]
        if d.size:
            sample_period = float(np.median(d))
            assumed.append(f"sample_period = {sample_period:g} s (median step of the 'time' column)")
        else:
            assumed.append("sample_period = 1 s (the 'time' column does not advance)")
    else:
        assumed.append("sample_period = 1 s (no 'time' column)" if "time" not in present else
                       "sample_period = 1 s (the 'time' column is not numbers of seconds)")
        if "time" not in present:
            table = table.append_column("time", pa.array(step * sample_period, type=pa.float64()))
    if "terminated" not in present:
        table = table.append_column("terminated", pa.array(np.zeros(n, bool)))
        assumed.append("no terminal transitions (no 'terminated' column)")
    if "truncated" not in present:
        terminated = column_numpy(table, "terminated") if pa.types.is_boolean(
            table.schema.field("terminated").type) else np.zeros(n, bool)
        last = np.r_[starts[1:], True] if n else np.zeros(0, bool)
        table = table.append_column("truncated", pa.array(last & ~terminated))
        assumed.append("each episode's last row truncated (unless terminated)")
    low = high = [0.0] * max(n_act, 0)
    try:
        u = column_numpy(table, "action")
        if n and u.ndim == 2 and u.shape[1] == n_act and np.all(np.isfinite(u)):
            low, high = u.min(axis=0).tolist(), u.max(axis=0).tolist()
    except (pa.ArrowException, ValueError, TypeError):
        pass  # a malformed action column: _check_table names it
    assumed.append(f"action bounds = the data's min {low} and max {high}")
    n_episodes = int(np.unique(episode).size) if n else 0
    if "episode" in present:
        assumed.append(f"{n_episodes} episode{'' if n_episodes == 1 else 's'} (from the 'episode' column)")
    order = [name for name, *_ in _COLUMNS if name in table.column_names]
    table = table.select(order + [c for c in table.column_names if c not in order])
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "system": {"name": "unknown", "params": {}},
            "sample_period": sample_period, "control_period": sample_period,
            "action_bounds": {"low": low, "high": high}, "n_obs": max(n_obs, 0), "n_act": max(n_act, 0),
            "n_state": max(width("state"), 0) if "state" in present else 0,
            "units": {"observation": _default_units("y", max(n_obs, 0)),
                      "action": _default_units("u", max(n_act, 0)), "cost": {"name": "j", "unit": ""}},
            "seed": None, "n_rows": n, "n_episodes": n_episodes,
            "diagnostic_columns": [c for c in DIAGNOSTIC_COLUMNS if c in present],
            "source": {"plain_parquet": path.name, "assumed": assumed}}
    return table, meta


def _warn_plain(path: Path, meta: dict[str, Any]) -> None:
    """The DatasetWarning of a plain Parquet file (once it is valid): what was assumed."""
    warnings.warn(f"{path}: a plain Parquet file without '{METADATA_KEY.decode()}' metadata; assumed "
                  + "; ".join(meta["source"]["assumed"]) + ". Fix: write it with "
                  "pipeline.data.dataset.write_dataset to record the real values", DatasetWarning,
                  stacklevel=3)


def _check_table(path: Path, table: pa.Table, meta: dict[str, Any]) -> None:
    widths = {"n_obs": int(meta["n_obs"]), "n_act": int(meta["n_act"]),
              "n_state": int(meta.get("n_state", 0))}
    present = set(table.column_names)
    for name, other in (("state", "next_state"), ("next_state", "state")):
        if name in present and other not in present:  # Dataset.transitions() reads both or neither
            raise _fail(path, other, f"the column {name!r} is present but {other!r} is missing; the "
                        "true state x_n and x_n+1 are stored together (or not at all)",
                        f"add the column {other!r} (the true state {'x_n+1' if other == 'next_state' else 'x_n'}), "
                        f"or drop the column {name!r}")
    for name, kind, role, _ in _COLUMNS:
        if name not in present:
            if role == "diagnostic":
                continue
            raise _fail(path, name, "required column is missing",
                        f"add the column {name!r} (see docs/datasets.md), or {_REGENERATE}")
        col = table.column(name)
        typ = col.type
        if col.null_count:
            raise _fail(path, name, f"{col.null_count} null values", "drop or fill those rows")
        if kind in widths:
            width = widths[kind]
            if not (pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ) or pa.types.is_large_list(typ)):
                raise _fail(path, name, f"expected a list column of {width} floats per row, found {typ}",
                            f"store one fixed-size list of {width} float64 per row")
            if not (pa.types.is_floating(typ.value_type) or pa.types.is_integer(typ.value_type)):
                raise _fail(path, name, f"list values must be numbers, found {typ.value_type}",
                            "store float64 values")
            if pa.types.is_fixed_size_list(typ):
                if typ.list_size != width:
                    raise _fail(path, name, f"rows have {typ.list_size} entries, expected {width} "
                                f"(metadata {kind} = {width})", f"store {width} entries per row, or "
                                f"fix the metadata {kind}")
            else:
                lengths = pc.list_value_length(col.combine_chunks()).to_numpy(zero_copy_only=False)
                bad = np.flatnonzero(lengths != width)
                if bad.size:
                    raise _fail(path, name, f"ragged or wrong-sized lists: row {int(bad[0])} has "
                                f"{int(lengths[bad[0]])} entries, expected {width} ({kind} in metadata)",
                                f"store exactly {width} entries in every row")
            values = col.combine_chunks().flatten()
            if values.null_count:
                raise _fail(path, name, "list entries hold nulls", "drop or fill those rows")
        elif kind == "int":
            if not pa.types.is_integer(typ):
                raise _fail(path, name, f"expected int64, found {typ}", "store integers")
            top = pc.max(col).as_py() if typ == pa.uint64() else None
            if top is not None and top > np.iinfo(np.int64).max:  # a cast to int64 would wrap it
                raise _fail(path, name, f"holds {top}, beyond int64 (at most {np.iinfo(np.int64).max}), "
                            "which a cast to int64 would wrap to a negative number",
                            f"renumber the {'episodes' if name == 'episode' else 'steps'} within int64 "
                            "(e.g. numpy.unique(ids, return_inverse=True)[1] numbers them 0, 1, ...)")
            continue
        elif kind == "bool":
            if not pa.types.is_boolean(typ):
                raise _fail(path, name, f"expected bool, found {typ}", "store booleans")
            continue
        else:
            if not (pa.types.is_floating(typ) or pa.types.is_integer(typ)):
                raise _fail(path, name, f"expected float64, found {typ}", "store float64 values")
            values = col.combine_chunks()
        v = values.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
        per_row = max(widths[kind] if kind in widths else 1, 1)
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise _fail(path, name, f"holds NaN or inf ({bad.size} values, first at row "
                        f"{int(bad[0]) // per_row})", "drop or repair those rows")
        bad = np.flatnonzero(np.abs(v) > VALUE_LIMIT)
        if bad.size:
            raise _fail(path, name, f"holds values beyond +-{VALUE_LIMIT:g} ({bad.size} values, first "
                        f"{v[bad[0]]:g} at row {int(bad[0]) // per_row}), which overflow float64 once "
                        "squared", "drop those rows, or rescale the signal (e.g. to SI units)")
    episode = column_numpy(table, "episode")
    if _split_episode(episode):
        raise _fail(path, "episode", SPLIT_EPISODE, "sort the rows by (episode, step)")
    back = _step_back(episode, column_numpy(table, "step"))
    if back:
        raise _fail(path, "step", f"{back}; the steps of an episode must increase (the rows in "
                    "step order, each episode under its own id)",
                    "sort the rows by (episode, step), and give every episode its own 'episode' id")
    if len(meta["action_bounds"].get("low", [])) != widths["n_act"]:
        raise _fail(path, None, f"metadata action_bounds.low must have {widths['n_act']} entries",
                    _REGENERATE)


def read_dataset(path: str | os.PathLike) -> Dataset:
    """Read and validate a dataset file; raise `DatasetError` naming the file, column and fix."""
    path = Path(path)
    if path.is_dir():
        raise DatasetError(f"{path}: a folder, not a dataset file; fix: pass one of its .parquet files "
                           f"(a folder of shards is read whole by python -m pipeline task=from_dataset "
                           f"data.path={path})")
    if not path.is_file():
        raise DatasetError(f"{path}: no such dataset file; fix: check the path, or generate the "
                           "dataset first (python -m pipeline)")
    try:
        pfile = pq.ParquetFile(path)
        schema = pfile.schema_arrow
    except (pa.ArrowException, OSError) as exc:
        raise parquet_error(path, exc, f"{_REGENERATE}, or copy it again") from None
    plain = METADATA_KEY not in (schema.metadata or {})
    meta = None if plain else read_metadata(path, schema)
    try:
        table = pfile.read()
    except (pa.ArrowException, OSError) as exc:
        raise _fail(path, None, f"the data pages cannot be read, the file is truncated or corrupt "
                    f"({exc})", f"{_REGENERATE}, or copy it again") from None
    if plain:
        table, meta = _plain_parquet(path, table)
    _check_table(path, table, meta)
    if "n_rows" in meta and int(meta["n_rows"]) != table.num_rows:
        raise _fail(path, None, f"holds {table.num_rows} rows but its metadata says {meta['n_rows']}",
                    _REGENERATE)
    if plain:  # said only for a file that is read: a refused one gets its error alone
        _warn_plain(path, meta)
    table = _documented_types(table, meta)
    return Dataset(path=path, frame=pl.from_arrow(table), metadata=meta, _table=table)


def _documented_types(table: pa.Table, meta: dict[str, Any]) -> pa.Table:
    """The dataset columns of a valid `table` in their documented types: int64 ids, float64
    time and cost, fixed_size_list<float64>[width] vectors (pl.Array in polars), whatever the
    file stored (a plain Parquet file's List(Float64), Int32 episode or Int64 time). A file of
    write_dataset has them already and is returned as it is; other columns are kept."""
    widths = {"n_obs": int(meta["n_obs"]), "n_act": int(meta["n_act"]),
              "n_state": int(meta.get("n_state", 0))}
    for name, kind, _, _ in _COLUMNS:
        if name not in table.column_names:
            continue
        if kind in widths:
            want = pa.list_(pa.float64(), widths[kind])
        else:
            want = {"int": pa.int64(), "float": pa.float64(), "bool": pa.bool_()}[kind]
        old = table.schema.field(name)
        if old.type == want:
            continue
        col = table.column(name).combine_chunks()
        if kind in widths:  # values checked (sizes, no nulls) by _check_table
            values = col.flatten().cast(pa.float64(), safe=False)
            col = pa.FixedSizeListArray.from_arrays(values, widths[kind])
        else:
            col = col.cast(want, safe=kind != "float")
        i = table.column_names.index(name)
        table = table.set_column(i, pa.field(name, want, nullable=old.nullable, metadata=old.metadata), col)
    return table


def load(path: str | os.PathLike) -> pl.DataFrame:
    """The validated polars DataFrame of a dataset (``pl.read_parquet`` works too)."""
    return read_dataset(path).frame


def transitions_to_frame(transitions: Transitions) -> pl.DataFrame:
    """A polars frame with the dataset columns (no metadata), e.g. for interactive work."""
    n_obs, n_act, n_state = _check_transitions(transitions, "transitions_to_frame")
    meta = {"n_obs": n_obs, "n_act": n_act, "n_state": n_state}
    return pl.from_arrow(_arrow_table(transitions, meta))


def frame_to_transitions(frame: pl.DataFrame) -> Transitions:
    """The inverse of `transitions_to_frame`."""
    table = frame.to_arrow()
    n = table.num_rows

    def get(name: str) -> np.ndarray:
        return column_numpy(table, name)

    has_state = "state" in table.column_names
    return Transitions(
        episode=get("episode"), step=get("step"), time=get("time"),
        state=get("state") if has_state else np.empty((n, 0)),
        observation=get("observation"), action=get("action"), cost=get("cost"),
        next_state=get("next_state") if has_state else np.empty((n, 0)),
        next_observation=get("next_observation"), terminated=get("terminated"),
        truncated=get("truncated"),
    )


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.data.dataset {check,to-minari,from-minari} ...``."""
    import argparse
    import sys

    # the importable module, not __main__, so errors and classes are the same everywhere
    from pipeline.data import dataset as this
    from pipeline.data import minari_io
    from pipeline.errors import one_line_warnings

    one_line_warnings()

    parser = argparse.ArgumentParser(prog="python -m pipeline.data.dataset",
                                     description="Check a dataset file, or convert it to and from Minari.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("check", help="validate a dataset file and print its shape")
    p.add_argument("file", metavar="FILE")

    def check(a) -> None:
        ds = this.read_dataset(a.file)
        print(f"{a.file}: {len(ds)} rows, {ds.metadata['n_episodes']} episodes, n_obs {ds.n_obs}, "
              f"n_act {ds.n_act}, sample_period {ds.metadata['sample_period']:g} s")

    p.set_defaults(run=check)
    minari_io.add_commands(sub)
    args = parser.parse_args(argv)
    try:
        args.run(args)
    except this.DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

