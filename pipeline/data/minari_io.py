"""Minari interop: our dataset files to and from local Minari datasets (offline-RL convention).

    python -m pipeline.data.dataset to-minari datasets/pendulum/<key16>.parquet lwlspi/pendulum-v0
    python -m pipeline.data.dataset from-minari lwlspi/pendulum-v0 pendulum.parquet

Minari (``pip install 'lwlspi[minari]'``) is imported only when a function here is called.
Local datasets only: nothing is downloaded. The Minari root is ``--root`` (default
``./datasets/minari``, i.e. under ``paths.out``), passed to Minari as
``MINARI_DATASETS_PATH``, never ``~/.minari``. Data format: Minari's ``arrow`` (pyarrow is
already a dependency; hdf5 would add h5py).

The mapping (docs/datasets.md, "Minari"):

    ours                                  Minari, per episode of T steps
    observation rows + last next_obs      observations  (T + 1, R)
    action                                actions       (T, Q)
    cost                                  rewards = -cost (T,)
    terminated / truncated                terminations / truncations (T,)
    episode, step, time                   infos["episode" | "step" | "time"]  (T + 1, 1)
    state + last next_state (if any)      infos["state"]  (T + 1, P)
    metadata (JSON)                       dataset metadata key "lwlspi_dataset"

An episode of ours whose readings do not chain (next_observation[t] != observation[t+1], e.g.
after a dropped row of a log) becomes several Minari episodes, one per unbroken run, so
nothing is lost; the ``episode`` info brings the original index back.

A dataset id is ``NAME-vN`` or ``NAMESPACE/NAME-vN`` (checked before anything is written).
`to_minari` writes into a hidden temporary folder inside the root and renames the finished
dataset into place, so a failed write leaves nothing Minari would see.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np

from pipeline.data.dataset import DatasetError, read_dataset, write_dataset
from sims.transitions import Transitions

META_KEY = "lwlspi_dataset"
DEFAULT_ROOT = Path("datasets") / "minari"
ID_EXAMPLE = "pendulum/babble-v0"
# Minari's own grammar (minari.dataset.minari_dataset.DATASET_ID_RE), with the version
# required: its parse_dataset_id fails with a TypeError on an id without one.
_ID_RE = re.compile(r"(?:(?P<namespace>[-_\w][-_\w/]*[-_\w]+)/)?(?P<name>[-_\w]+?)-v(?P<version>\d+)")
_NAMESPACE_FILE = "namespace_metadata.json"  # minari.namespace.NAMESPACE_METADATA_FILENAME


def _minari():
    try:
        import minari
    except ImportError as exc:
        raise DatasetError("Minari interop needs the optional extra minari; fix: pip install "
                           "'lwlspi[minari]' (or pip install 'minari[arrow]')") from exc
    return minari


@contextlib.contextmanager
def minari_root(root: str | os.PathLike | None):
    """Point Minari at `root` (MINARI_DATASETS_PATH) for the duration of the block."""
    root = Path(root if root is not None else DEFAULT_ROOT).resolve()
    root.mkdir(parents=True, exist_ok=True)
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield root
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def check_id(dataset_id: str) -> str:
    """`dataset_id` if it is a Minari id ``NAME-vN`` or ``NAMESPACE/NAME-vN``, else DatasetError."""
    if not isinstance(dataset_id, str) or not _ID_RE.fullmatch(dataset_id):
        raise DatasetError(f"{dataset_id!r} is not a Minari dataset id, which is NAME-vN or "
                           f"NAMESPACE/NAME-vN (letters, digits, _ and -); fix: pass e.g. {ID_EXAMPLE}")
    return dataset_id


def _local_ids(root: Path) -> tuple[list[str], list[Path]]:
    """(ids, malformed): the dataset folders under `root` (those holding ``data``, as Minari
    finds them; hidden folders skipped), split into valid ids and folders whose path is not
    an id (Minari's list_local_datasets fails with a TypeError on those)."""
    ids, malformed = [], []
    if not root.is_dir():
        return ids, malformed

    def walk(folder: Path) -> None:
        for child in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if (child / "data").is_dir():
                rel = child.relative_to(root).as_posix()
                (ids.append(rel) if _ID_RE.fullmatch(rel) else malformed.append(child))
            else:
                walk(child)

    walk(root)
    return ids, malformed


def _runs(tr: Transitions) -> list[slice]:
    """Row ranges that are one unbroken sequence of readings within one episode."""
    n = len(tr)
    if n == 0:
        return []
    same_ep = tr.episode[1:] == tr.episode[:-1]
    chained = np.all(tr.next_observation[:-1] == tr.observation[1:], axis=1)
    if tr.state.shape[1]:
        chained &= np.all(tr.next_state[:-1] == tr.state[1:], axis=1)
    cut = np.flatnonzero(~(same_ep & chained)) + 1
    edges = np.r_[0, cut, n]
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def to_minari(dataset_path: str | os.PathLike, dataset_id: str, *, root=None,
              overwrite: bool = False, description: str | None = None):
    """Write our dataset file as the local Minari dataset `dataset_id`; returns its folder.

    Minari writes into a hidden temporary root inside `root`; the finished dataset (and its
    namespace's metadata file, if the namespace is new) is then renamed into place, and an
    existing one (`overwrite`) replaced only then. A failure leaves no new file in `root`.
    """
    check_id(dataset_id)
    minari = _minari()
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    ds = read_dataset(dataset_path)
    tr = ds.transitions()
    if len(tr) == 0:
        raise DatasetError(f"{dataset_path}: the dataset has no rows; fix: pass a non-empty dataset")
    dt = float(ds.metadata["sample_period"])
    buffers = []
    for i, sl in enumerate(_runs(tr)):
        rows = np.arange(sl.start, sl.stop)
        infos = {
            "episode": np.r_[tr.episode[rows], tr.episode[rows[-1]]][:, None].astype(np.int64),
            "step": np.r_[tr.step[rows], tr.step[rows[-1]] + 1][:, None].astype(np.int64),
            "time": np.r_[tr.time[rows], tr.time[rows[-1]] + dt][:, None].astype(np.float64),
        }
        if tr.state.shape[1]:
            infos["state"] = np.concatenate([tr.state[rows], tr.next_state[rows[-1:]]])
        buffers.append(EpisodeBuffer(
            id=i, observations=np.concatenate([tr.observation[rows], tr.next_observation[rows[-1:]]]),
            actions=tr.action[rows], rewards=-tr.cost[rows],
            terminations=tr.terminated[rows].astype(bool), truncations=tr.truncated[rows].astype(bool),
            infos=infos))
    low, high = ds.action_bounds
    obs_space = gym.spaces.Box(-np.inf, np.inf, shape=(ds.n_obs,), dtype=np.float64)
    act_space = gym.spaces.Box(low, high, shape=(ds.n_act,), dtype=np.float64)
    system = ds.metadata.get("system", {})
    where = Path(root if root is not None else DEFAULT_ROOT).resolve()
    folder = where / dataset_id
    if folder.exists() and not overwrite:
        raise DatasetError(f"{folder}: the Minari dataset {dataset_id!r} exists; fix: pass "
                           "--overwrite, or another NAME")
    where.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(dir=where, prefix=".to-minari-"))  # hidden: Minari skips it
    try:
        with minari_root(scratch), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # Minari's advice on author/code links/env specs
            try:
                created = minari.create_dataset_from_buffers(
                    dataset_id, buffers, observation_space=obs_space, action_space=act_space,
                    algorithm_name=str((ds.metadata.get("exploration") or {}).get("kind", "recorded")),
                    description=description or (
                        f"LWLSPI dataset {Path(dataset_path).name}: system "
                        f"{system.get('name') if isinstance(system, dict) else system}, rewards = -cost"),
                    data_format="arrow")
            except ValueError as exc:
                raise DatasetError(f"{dataset_path}: Minari refused it as {dataset_id!r} ({exc}); fix: "
                                   "check the file (python -m pipeline.data.dataset check FILE)") from None
            created.storage.update_metadata({META_KEY: json.dumps(ds.metadata, sort_keys=True)})
        _move_into_place(scratch, where, dataset_id)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return folder


def _move_into_place(scratch: Path, root: Path, dataset_id: str) -> None:
    """Rename the dataset `dataset_id` written under `scratch` to `root`, replacing an old one
    only once the new one is in place (the old one is moved into `scratch`, then removed)."""
    namespace = _ID_RE.fullmatch(dataset_id)["namespace"]
    if namespace is not None:
        (root / namespace).mkdir(parents=True, exist_ok=True)
        made = scratch / namespace / _NAMESPACE_FILE
        if made.is_file() and not (root / namespace / _NAMESPACE_FILE).exists():
            os.replace(made, root / namespace / _NAMESPACE_FILE)
    new, target, old = scratch / dataset_id, root / dataset_id, scratch / ".replaced"
    if target.exists():
        os.replace(target, old)
    try:
        os.replace(new, target)
    except OSError:
        if old.exists():
            os.replace(old, target)
        raise


def _leaves(space, path: str = "") -> list[tuple[str, object]]:
    """The Box leaves of a (nested) Dict or Tuple space, in the space's own order: (path, Box).
    Paths join Dict keys and Tuple places with dots ("achieved_goal", "arm.0")."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Box):
        return [(path, space)]
    if isinstance(space, gym.spaces.Dict):
        items = list(space.spaces.items())
    elif isinstance(space, gym.spaces.Tuple):
        items = [(str(i), s) for i, s in enumerate(space.spaces)]
    else:
        raise DatasetError(f"{path + ' ' if path else ''}is {space}: only Box spaces, and Dict or Tuple "
                           "spaces of them, are imported; fix: flatten or convert the dataset first")
    return [leaf for k, s in items for leaf in _leaves(s, f"{path}.{k}" if path else k)]


def _pick(value, path: str):
    """The array at a leaf path of a Dict/Tuple episode value (dicts and tuples of arrays)."""
    for part in path.split(".") if path else []:
        value = value[part] if isinstance(value, dict) else value[int(part)]
    return value


def _flat_columns(space, keys, what: str, dataset_id: str) -> list[tuple[str, object]]:
    """The leaves read into the flat columns: all (in the space's order) or those of `keys`
    (in the order given; a key names a leaf or a Dict/Tuple holding several). DatasetError
    naming the dataset and the space when a leaf is not a Box."""
    try:
        leaves = _leaves(space)
    except DatasetError as e:
        raise DatasetError(f"{dataset_id!r}: its {what} space {e}") from None
    if keys is None:
        return leaves
    if leaves and leaves[0][0] == "":  # a Box space: one array, no keys to choose from
        raise DatasetError(f"{dataset_id!r}: its {what}s are a single array (a Box space of shape "
                           f"{leaves[0][1].shape}), not a dict, so there are no {what} keys; fix: "
                           f"leave out --{what}-keys, which applies only to Dict (or Tuple) "
                           f"{what} spaces")
    keys = [str(k).strip() for k in keys if str(k).strip()]
    if not keys:
        raise DatasetError(f"{dataset_id!r}: no {what} key given; its {what} keys are "
                           f"{', '.join(p for p, _ in leaves)}; fix: pass some of those, or leave "
                           f"out --{what}-keys to keep all")
    chosen = []
    for k in keys:
        hit = [leaf for leaf in leaves if leaf[0] == k or leaf[0].startswith(k + ".")]
        if not hit:
            raise DatasetError(f"{dataset_id!r}: no {what} key {k!r}; its {what} keys are "
                               f"{', '.join(p for p, _ in leaves)}; fix: pass some of those")
        chosen += [leaf for leaf in hit if leaf not in chosen]
    return chosen


def _flatten(value, leaves, rows: int) -> np.ndarray:
    """A Box, Dict or Tuple episode value as one float64 array (rows, width): each leaf
    flattened per row, concatenated in the order of `leaves`."""
    return np.concatenate([np.asarray(_pick(value, p), dtype=np.float64).reshape(rows, -1)
                           for p, _ in leaves], axis=1)


def from_minari(dataset_id: str, out_path: str | os.PathLike, *, root=None,
                sample_period: float | None = None, observation_keys=None) -> Path:
    """Write the local Minari dataset `dataset_id` as our dataset file; returns the path.

    A dataset written by `to_minari` comes back bit-identical (the same arrays, steps,
    times and metadata). Any other Minari dataset gets cost = -reward, steps counted from 0,
    time = step * `sample_period` (default 1 s), and the action bounds of its action space
    (the data's min/max where infinite). Its spaces may be Box, or Dict / Tuple of Boxes
    (goal-conditioned datasets: observation, achieved_goal, desired_goal): each is
    flattened, its leaves concatenated in the space's order, and the metadata's
    ``source.observation_columns`` / ``action_columns`` say which columns came from which
    leaf. observation_keys : the Dict keys (or dotted paths) to keep, in this order
    (default: all). A `sample_period` that is not a positive number, an `out_path` that is a
    folder and keys for a Box space are DatasetErrors raised before anything is written.
    """
    check_id(dataset_id)
    if sample_period is not None:
        try:
            positive = math.isfinite(float(sample_period)) and float(sample_period) > 0
        except (TypeError, ValueError):
            positive = False
        if not positive:
            raise DatasetError(f"--sample-period must be a positive number of seconds per step, got "
                               f"{sample_period!r}; fix: pass the dataset's step, e.g. --sample-period 0.05")
    out_path = Path(out_path)
    if out_path.is_dir():
        raise DatasetError(f"{out_path}: is a folder, not a dataset file; fix: pass a file path, e.g. "
                           f"{out_path / 'dataset.parquet'}")
    minari = _minari()
    where = Path(root if root is not None else DEFAULT_ROOT).resolve()
    if not (where / dataset_id / "data").is_dir():
        raise _not_found(where, dataset_id)
    with minari_root(where):
        try:
            mds = minari.load_dataset(dataset_id)
        except (OSError, ValueError, KeyError) as exc:  # JSONDecodeError is a ValueError
            raise DatasetError(f"{where / dataset_id}: not a readable Minari dataset ({type(exc).__name__}: "
                               f"{exc}); fix: write it again (to-minari --overwrite), or remove the "
                               "folder") from None
        meta_text = mds.storage.metadata.get(META_KEY)

        obs_leaves = _flat_columns(mds.observation_space, observation_keys, "observation", dataset_id)
        act_leaves = _flat_columns(mds.action_space, None, "action", dataset_id)
        cols: dict[str, list[np.ndarray]] = {k: [] for k in (
            "episode", "step", "time", "state", "observation", "action", "cost", "next_state",
            "next_observation", "terminated", "truncated")}
        dt = float(sample_period) if sample_period is not None else 1.0
        for k, ep in enumerate(_episodes(mds, where / dataset_id)):
            T = int(np.asarray(ep.rewards).shape[0])
            obs = _flatten(ep.observations, obs_leaves, T + 1)
            infos = ep.infos or {}
            ours = meta_text is not None and {"episode", "step", "time"} <= set(infos)
            cols["observation"].append(obs[:-1])
            cols["next_observation"].append(obs[1:])
            cols["action"].append(_flatten(ep.actions, act_leaves, T))
            cols["cost"].append(-np.asarray(ep.rewards, dtype=np.float64))
            cols["terminated"].append(np.asarray(ep.terminations, dtype=bool))
            cols["truncated"].append(np.asarray(ep.truncations, dtype=bool))
            if ours:
                cols["episode"].append(np.asarray(infos["episode"])[:-1, 0].astype(np.int64))
                cols["step"].append(np.asarray(infos["step"])[:-1, 0].astype(np.int64))
                cols["time"].append(np.asarray(infos["time"])[:-1, 0].astype(np.float64))
            else:
                cols["episode"].append(np.full(T, k, np.int64))
                cols["step"].append(np.arange(T, dtype=np.int64))
                cols["time"].append(np.arange(T) * dt)
            state = np.asarray(infos["state"], dtype=np.float64) if ours and "state" in infos else np.empty((T + 1, 0))
            cols["state"].append(state[:-1])
            cols["next_state"].append(state[1:])
        if not cols["cost"]:
            raise DatasetError(f"{dataset_id!r}: the Minari dataset has no episodes; fix: pass one with data")
        tr = Transitions(**{k: np.concatenate(v) for k, v in cols.items()})
        if meta_text is not None:
            metadata = json.loads(meta_text)
        else:
            low = np.concatenate([np.asarray(b.low, np.float64).ravel() for _, b in act_leaves])
            high = np.concatenate([np.asarray(b.high, np.float64).ravel() for _, b in act_leaves])
            low = np.where(np.isfinite(low), low, tr.action.min(axis=0))
            high = np.where(np.isfinite(high), high, tr.action.max(axis=0))
            spec = mds.spec
            metadata = {"system": {"name": f"minari:{dataset_id}", "params": {}},
                        "sample_period": dt, "action_bounds": {"low": low.tolist(), "high": high.tolist()},
                        "units": {"cost": {"name": "-reward", "unit": ""}},
                        "source": {"minari": dataset_id, "env_spec": str(getattr(spec, "env_spec", None)),
                                   "observation_columns": _column_sources(obs_leaves),
                                   "action_columns": _column_sources(act_leaves)}}
    try:
        return write_dataset(out_path, tr, metadata)
    except OSError as exc:  # the output path: a missing permission, a folder in the way, a full disk
        raise DatasetError(f"{out_path}: cannot write the dataset file ({exc.strerror or exc}); fix: "
                           "pass a writable file path") from None


def _episodes(mds, folder: Path):
    """The episodes of a loaded Minari dataset; a failure of Minari's own reading (a truncated
    or damaged episode file, infos that Minari wrote but cannot decode) is one DatasetError
    naming `folder`, not Minari's or pyarrow's traceback. Only the reading is caught: errors of
    the conversion itself are raised as they are."""
    import pyarrow as pa

    episodes = None
    while True:
        try:
            if episodes is None:  # Minari reads some episode files here already
                episodes = iter(mds.iterate_episodes())
            ep = next(episodes)
        except StopIteration:
            return
        except (OSError, ValueError, KeyError, IndexError, TypeError, pa.ArrowException) as exc:
            text = " ".join(str(exc).split())
            raise DatasetError(f"{folder}: Minari cannot read its episode data ({type(exc).__name__}: "
                               f"{text:.300}); fix: write the dataset again (to-minari --overwrite), "
                               "or remove the folder") from None
        yield ep


def _not_found(where: Path, dataset_id: str) -> DatasetError:
    """The error for a missing dataset: the ids the root holds, and any folder in it that
    Minari would choke on (a dataset folder whose path is not an id)."""
    ids, malformed = _local_ids(where)
    text = (f"{where / dataset_id}: no local Minari dataset {dataset_id!r}; fix: pass one of "
            f"{ids or 'none (this root holds no dataset)'} or --root FOLDER (nothing is downloaded)")
    if malformed:
        text += (f"; also remove {', '.join(str(p) for p in malformed)}: a dataset folder whose "
                 "path is not an id NAME-vN, which Minari cannot list")
    return DatasetError(text)


def _column_sources(leaves) -> list[dict]:
    """Which flat columns each leaf became: [{"key": path, "columns": [a, b]}] (b exclusive)."""
    out, a = [], 0
    for p, space in leaves:
        n = int(np.prod(space.shape)) if space.shape else 1
        out.append({"key": p or None, "columns": [a, a + n]})
        a += n
    return out


def main_to(args) -> None:
    print(to_minari(args.file, args.name, root=args.root, overwrite=args.overwrite))


def main_from(args) -> None:
    keys = [k for k in args.observation_keys.split(",") if k.strip()] if args.observation_keys else None
    print(from_minari(args.name, args.out, root=args.root, sample_period=args.sample_period,
                      observation_keys=keys))


def add_commands(sub) -> None:
    """The to-minari / from-minari subcommands of ``python -m pipeline.data.dataset``."""
    root_help = (f"Minari dataset root (MINARI_DATASETS_PATH), default ./{DEFAULT_ROOT} under the "
                 "current folder; never ~/.minari")
    p = sub.add_parser("to-minari", help="write a dataset file as a local Minari dataset")
    p.add_argument("file", metavar="FILE", help="our dataset (.parquet)")
    p.add_argument("name", metavar="NAME", help="Minari dataset id, e.g. lwlspi/pendulum-v0")
    p.add_argument("--root", default=None, help=root_help)
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset NAME")
    p.set_defaults(run=main_to)
    p = sub.add_parser("from-minari", help="write a local Minari dataset as a dataset file")
    p.add_argument("name", metavar="NAME", help="Minari dataset id")
    p.add_argument("out", metavar="OUT.parquet", help="the dataset file to write")
    p.add_argument("--root", default=None, help=root_help)
    p.add_argument("--sample-period", type=float, default=None,
                   help="seconds per step for a dataset not written by to-minari (default 1)")
    p.add_argument("--observation-keys", default=None, metavar="K1,K2",
                   help="a Dict observation space: the keys to keep, in this order (default all), "
                        "e.g. observation,desired_goal")
    p.set_defaults(run=main_from)


__all__ = ["DEFAULT_ROOT", "META_KEY", "add_commands", "check_id", "from_minari", "minari_root", "to_minari"]
