"""Config helpers: the project-root resolver, validation, multi-task expansion, compose.

Validation runs on the whole config before any stage starts; a bad value raises
`ConfigError` with one line that names the key and the allowed range, which the entry
point prints (no traceback) before exiting with status 2.
"""

from __future__ import annotations

import math
import re
import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf, SCMode
from omegaconf.errors import (
    InterpolationResolutionError,
    InterpolationToMissingValueError,
    MissingMandatoryValue,
    OmegaConfBaseException,
)

import pipeline.params  # noqa: F401  (registers the typed model config with Hydra's ConfigStore)
from pipeline.paths import CONF_DIR, default_out

# ${lwlspi_root:} is the project root (the default paths.out); ${lwlspi_or:a,b} the first non-null.
if not OmegaConf.has_resolver("lwlspi_root"):
    OmegaConf.register_new_resolver("lwlspi_root", lambda: str(default_out()))
if not OmegaConf.has_resolver("lwlspi_or"):
    OmegaConf.register_new_resolver("lwlspi_or", lambda *args: next((a for a in args if a is not None), None))

CONFIG_NAME = "config"


class ConfigError(ValueError):
    """An invalid config value; the message is one line naming the key and what is allowed."""


@dataclass(frozen=True)
class Source:
    """Where `compose` reads the configs: the primary config's name, its folder (None: conf/) and
    a folder searched after it (``python -m pipeline --config-name / --config-path / --config-dir``)."""

    name: str = CONFIG_NAME
    folder: Path | None = None
    extra: Path | None = None

    def folders(self) -> list[Path]:
        return [self.folder or CONF_DIR] + ([self.extra] if self.extra is not None else [])


SOURCE = Source()  # set by the command line (pipeline.__main__) before anything is composed


def _running_app():
    """The Hydra config of the app this code runs in (a job of python -m pipeline), else None
    (HydraConfig outlives an app run in the same process; GlobalHydra does not)."""
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if GlobalHydra.instance().is_initialized() and HydraConfig.initialized() else None


def config_folders() -> list[Path]:
    """The folders of the config groups, in search order: a Hydra run's own search path, or SOURCE."""
    app = _running_app()
    if app is not None:
        return [Path(s.path) for s in app.runtime.config_sources if s.schema == "file"]
    return SOURCE.folders()


def group_options(group: str) -> list[str]:
    """The options of a config group (conf/<group>/*.yaml, in every config folder)."""
    return sorted({p.stem for folder in config_folders() for p in (folder / group).glob("*.yaml")})


def task_names() -> list[str]:
    """The tasks of the config group conf/task/."""
    return group_options("task")


def experiment_names() -> list[str]:
    return group_options("experiment")


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------


def _get(cfg: DictConfig, key: str) -> Any:
    try:
        return OmegaConf.select(cfg, key, throw_on_missing=True)
    except (MissingMandatoryValue, InterpolationToMissingValueError):
        example = {"model.sigma2": "0.125", "model.w_min": "0.03", "model.gamma": "0.85",
                   "data.path": "FILE.parquet"}.get(key, "VALUE")
        raise ConfigError(f"{key} is required for task={OmegaConf.select(cfg, 'task.name')}: "
                          f"set it on the command line, e.g. {key}={example}") from None
    except (InterpolationResolutionError, OmegaConfBaseException) as e:
        raise ConfigError(f"{key} could not be resolved: {str(e).splitlines()[0]}") from None


def _number(cfg, key, *, low=None, high=None, low_open=False, high_open=False, integer=False,
            allow_none=False, allowed: str):
    value = _get(cfg, key)
    if value is None and allow_none:
        return None
    bad = value is None or isinstance(value, bool) or not isinstance(value, (int, float))
    if not bad and integer and not (isinstance(value, int) or float(value).is_integer()):
        bad = True
    if not bad:
        v = value if isinstance(value, int) else float(value)  # an int compared exactly: float(2**63 - 1) is 2**63
        bad = ((isinstance(v, float) and not math.isfinite(v))
               or (not integer and isinstance(v, int) and abs(v) > MAX_FLOAT_INT)
               or (low is not None and (v <= low if low_open else v < low))
               or (high is not None and (v >= high if high_open else v > high)))
    if bad:
        raise ConfigError(f"{key} must be {allowed}, got {value!r}")
    return int(value) if integer else float(value)


def _mcap_keys(cfg: DictConfig) -> None:
    """data.mcap holds import_mcap's keyword arguments: a misspelt one is refused here, not in the
    load stage."""
    from pipeline.params import plain

    mcap = _get(cfg, "data.mcap")
    if mcap is not None and not isinstance(mcap, DictConfig):
        raise ConfigError(f"data.mcap must be a mapping of MCAP import arguments, got {plain(mcap)!r}: "
                          "give each as +data.mcap.KEY=VALUE (docs/datasets.md, MCAP)")
    if not mcap:
        return
    path = str(OmegaConf.select(cfg, "data.path"))
    if not path.lower().endswith(".mcap"):
        raise ConfigError(f"data.mcap.{next(iter(mcap.keys()))} has no effect on data.path={path} (the "
                          "data.mcap keys are read only for an .mcap log): remove it")
    import inspect

    from pipeline.data.mcap_io import import_mcap

    known = [n for n, p in inspect.signature(import_mcap).parameters.items()
             if p.kind is inspect.Parameter.KEYWORD_ONLY]
    unknown = sorted(set(mcap.keys()) - set(known))
    if unknown:
        raise ConfigError(f"data.mcap.{unknown[0]} is not an argument of the MCAP import; the arguments "
                          f"are {', '.join(known)} (docs/datasets.md, MCAP)")


_DEFAULTS: dict[tuple, dict] = {}


def _defaults(task: str) -> dict:
    """The config ``python -m pipeline task=TASK`` composes (unresolved): every key a run reads."""
    app = _running_app()
    name = app.job.config_name if app is not None else SOURCE.name
    key = (tuple(config_folders()), name)
    if key not in _DEFAULTS:  # the groups' keys do not depend on the task: one compose
        _DEFAULTS[key] = OmegaConf.to_container(compose([]), resolve=False)
    return {**_DEFAULTS[key], "task": OmegaConf.to_container(load_task(task), resolve=False)}


def unknown_key(node, ref, free=frozenset(), open_empty: bool = False,
                prefix: str = "") -> tuple[str, list[str]] | None:
    """The first key of `node` that `ref`, the defaults it stands against, does not have:
    (its dotted key, ref's keys at that level), or None. Mappings are followed into, and a
    list's mappings are checked against the union of the keys of ref's list's mappings. The
    values of the dotted keys in `free` take anything, and so do ref's empty mappings with
    `open_empty`."""
    if isinstance(node, dict) and isinstance(ref, dict):
        if open_empty and prefix and not ref:
            return None
        for k, v in node.items():
            key = f"{prefix}{k}"
            if k not in ref:
                return key, [str(r) for r in ref]
            if key in free:
                continue
            found = unknown_key(v, ref[k], free, open_empty, f"{key}.")
            if found:
                return found
    elif isinstance(node, list) and isinstance(ref, list):
        union: dict = {}
        for d in ref:
            if isinstance(d, dict):
                for k, v in d.items():
                    union.setdefault(k, v)
        for item in node if union else ():
            found = unknown_key(item, union, free, open_empty, prefix) if isinstance(item, dict) else None
            if found:
                return found
    return None


def _unknown_keys(cfg: DictConfig, task: str) -> None:
    """A key the defaults do not have (a misspelt ``+data.n_episode=5``) would be read by nothing:
    refused by name. An empty mapping of the defaults (task.params, data.mcap) takes any key, and
    what reads it checks them (the system, the MCAP import); model's are check_model's."""
    found = unknown_key(OmegaConf.to_container(cfg, resolve=False), _defaults(task), free={"model"},
                        open_empty=True)
    if found:
        raise ConfigError(_not_a_key(*found, task))


def _not_a_key(key: str, known, task) -> str:
    """The line for a dotted key the config does not have: the keys at its level, and the config
    file (or group folder) that holds them."""
    prefix = key.rpartition(".")[0]
    group = prefix.split(".")[0]
    where = ("conf/config.yaml" if not prefix else f"conf/task/{task}.yaml" if group == "task"
             else f"conf/{group}/")
    return f"{key} is not a key of {prefix or 'the config'}; the keys are {', '.join(sorted(map(str, known)))} ({where})"


def _system(cfg: DictConfig):
    """The simulated task's system, built from task.params (ConfigError if they do not fit it)."""
    from pipeline.params import system_params
    from pipeline.stages import make_system

    try:
        return make_system(system_params(cfg))
    except (TypeError, ValueError, KeyError) as e:
        bad = re.search(r"unexpected keyword argument '([^']+)'", str(e))
        if bad:
            raise ConfigError(f"task.params.{bad.group(1)} is not a parameter of the {cfg.task.system} system; "
                              f"the parameters are {', '.join(_system_parameters(str(cfg.task.system)))}") from None
        raise ConfigError(f"task.params could not build the {cfg.task.system} system: {e}") from None


def _system_parameters(system: str) -> list[str]:
    """The task.params a system takes (the fields of its sims parameter dataclass)."""
    import dataclasses

    import sims

    if system == "pendulum":
        return sorted([f.name for f in dataclasses.fields(sims.PendulumParams)] + ["sensor"])
    return sorted(f.name for f in dataclasses.fields(sims.DoorParams))


def _system_dims(env) -> tuple[int, int, tuple, float]:
    """(n_obs, n_act, (u_min, u_max), sample period) of a system."""
    return int(env.n_obs), int(env.n_act), (env.u_min.tolist(), env.u_max.tolist()), float(env.dt)


def _dims(cfg: DictConfig) -> tuple[int | None, int | None, tuple | None, float | None]:
    """`_system_dims` of a simulated task's system; Nones for a user's file."""
    if _get(cfg, "task.source") != "simulator":
        return None, None, None, None
    return _system_dims(_system(cfg))


def _stand_in(given, other, step: float):
    """A bound the config leaves null and no data gives yet: one unit beyond the other bound
    (so only the config's own values are judged), or +-1."""
    if given is not None:
        return given
    if other is None:
        return step
    return (np.asarray(other, dtype=float) + step).tolist()


def _mirror(cfg: DictConfig) -> None:
    """model.mirror: null or [S_y, S_u], two lists of numbers (their lengths and signs are
    checked by lwlspi against the data)."""
    from pipeline.params import plain

    value = plain(_get(cfg, "model.mirror"))
    number = lambda v: isinstance(v, int | float) and not isinstance(v, bool)  # noqa: E731
    if value is not None and not (isinstance(value, list) and len(value) == 2
                                  and all(isinstance(s, list) and all(map(number, s)) for s in value)):
        raise ConfigError(f"model.mirror must be null or [S_y, S_u], a list of signs +1/-1 per observation "
                          f"and per command dimension (e.g. [[1,-1,-1],[-1]]), got {value!r}")


def _float_or_list(cfg: DictConfig, key: str, allow_none: bool) -> None:
    """A value that must be a number or a list of numbers (null too where allowed)."""
    from pipeline.params import plain

    value = plain(_get(cfg, key))
    if value is None and allow_none:
        return
    items = value if isinstance(value, list) else [value]
    bad = [v for v in items if isinstance(v, bool) or not isinstance(v, int | float)]
    if bad:
        allowed = ("null, " if allow_none else "") + "a number or a list of numbers (one per dimension)"
        raise ConfigError(f"{key} must be {allowed}, got {value!r}")


def check_model(cfg: DictConfig, n_obs: int | None = None, n_act: int | None = None,
                bounds: tuple | None = None, dt: float | None = None) -> None:
    """Every switch of cfg.model, checked by lwlspi itself (LWLSPI.check_params) for data of
    n_obs observation and n_act action dimensions and action bounds (u_min, u_max), used where
    the config leaves them null, sampled every dt seconds (default: the task's system; for a
    user's file, the lengths the config itself gives, until the data is read; an unknown dt
    leaves the discount per sample to `model_params` after the load)."""
    from lwlspi import LWLSPI
    from pipeline.params import SWITCHES, LWLSPIConfig, execution_params, make_model, model_params

    known = {f for f in LWLSPIConfig.__dataclass_fields__}
    unknown = sorted(set(_get(cfg, "model").keys()) - known)
    if unknown:
        raise ConfigError(f"model.{unknown[0]} is not a switch of LWLSPI; the switches are "
                          f"{', '.join(sorted(known))} (conf/model/lwlspi.yaml)")
    for name in SWITCHES + ("u_min", "u_max"):
        _get(cfg, f"model.{name}")  # resolves, or names the missing key
    for name, allow_none in (("sigma2", False), ("u_min", True), ("u_max", True)):
        _float_or_list(cfg, f"model.{name}", allow_none)
    _mirror(cfg)
    if n_obs is None:
        n_obs, n_act, bounds, system_dt = _dims(cfg)
        dt = system_dt if dt is None else dt
    period = _get(cfg, "model.gamma_period")
    params = model_params(cfg, dt if dt is not None else (period or 1.0))  # (unknown dt: gamma_sample = gamma)
    lengths = lambda v: len(v) if isinstance(v, list) else 1  # noqa: E731
    if n_obs is None:
        n_obs = lengths(params["switches"]["sigma2"])
    if n_act is None:
        n_act = max(lengths(params["u_min"]), lengths(params["u_max"]))
    if bounds is None:  # bounds not known before the import (an .mcap)
        bounds = (_stand_in(params["u_min"], params["u_max"], -1.0),
                  _stand_in(params["u_max"], params["u_min"], 1.0))
    if params["u_min"] is None and params["u_max"] is None:  # the bounds are the data's (or stand-ins)
        lo, hi = np.broadcast_arrays(np.atleast_1d(bounds[0]), np.atleast_1d(bounds[1]))
        empty = np.flatnonzero(~(lo < hi))
        if empty.size:
            i = int(empty[0])
            raise ConfigError(f"the data's action bounds are empty in dimension {i} (every recorded "
                              f"command is {lo[i]:g}; without metadata they are the data's min and max): "
                              "set model.u_min and model.u_max")
    try:
        model = make_model(params, bounds, execution_params(cfg))
        assert isinstance(model, LWLSPI)
        model.check_params(n_obs, n_act)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"model.{str(e).splitlines()[0]}") from None
    _warn_wider_box(params, bounds, n_act)


def _warn_wider_box(params: dict, bounds, n_act: int) -> None:
    """A DatasetWarning where model.u_min/u_max open the box beyond the commands of the data
    (the file's or the system's bounds): the policy may then command what the data never
    tried, from the local models' extrapolation, and the system clips it."""
    from pipeline.data.dataset import DatasetWarning

    for name, given, data, wider in (("u_min", params["u_min"], bounds[0], np.less),
                                     ("u_max", params["u_max"], bounds[1], np.greater)):
        if given is None:
            continue
        g, d = np.broadcast_arrays(np.atleast_1d(np.asarray(given, float)), np.atleast_1d(np.asarray(data, float)))
        if g.shape != (n_act,):
            continue
        out = np.flatnonzero(wider(g, d))
        if out.size:
            i = int(out[0])
            text = (f"model.{name}={given} is beyond the data's command bound {d[i]:g} in dimension {i}: the "
                    f"policy may command what the data never tried (and the system clip it); leave "
                    f"model.{name} null for the data's bounds, or set it within them")
            if text not in _WARNED:  # once per process (the precheck and the job both check)
                _WARNED.add(text)
                warnings.warn(text, DatasetWarning, stacklevel=2)


_WARNED: set[str] = set()


# Sizes beyond these are refused before any work: a typo such as trials=1e9 would otherwise
# spend minutes planning, then fill the memory or the disk.
MAX_TRIALS = 10_000
MAX_SAMPLES = 10**8       # per trial (data.n_episodes x data.n_steps, or data.n_samples)
MAX_DURATION = 3600.0     # seconds of each test rollout
MAX_NOISE = 1e4           # noise.level: more drowns the data, and 1e300 overflows it
MAX_ROLLOUT_SAMPLES = 10**7  # test starts x rollout steps of one evaluation (about 0.5 GB of states, etc.)
MAX_FLOAT_INT = int(np.finfo(float).max)  # a whole number beyond it is no float


def validate(cfg: DictConfig) -> None:
    """Check one (single-task) config; raises ConfigError on the first bad value."""
    names = task_names()
    task = _get(cfg, "task.name")
    if task not in names:
        raise ConfigError(f"task must be one of {', '.join(names)}, got {task!r}")
    source = _get(cfg, "task.source")
    if source not in ("simulator", "dataset"):
        raise ConfigError(f"task.source must be 'simulator' or 'dataset', got {source!r}")
    _unknown_keys(cfg, str(task))
    _number(cfg, "trials", low=1, high=MAX_TRIALS, integer=True,
            allowed=f"an integer >= 1 (at most {MAX_TRIALS})")
    _number(cfg, "seed", low=0, high=2**63 - 1, integer=True, allowed="an integer >= 0 (below 2^63)")
    if source == "simulator":
        n_episodes = _number(cfg, "data.n_episodes", low=1, integer=True, allowed="an integer >= 1")
        factor = _number(cfg, "data.episodes_factor", low=1, integer=True, allowed="an integer >= 1")
        n_steps = _number(cfg, "data.n_steps", low=1, integer=True, allowed="an integer >= 1")
        n_samples = _number(cfg, "data.n_samples", low=1, integer=True, allow_none=True,
                            allowed="null or an integer >= 1")
        _number(cfg, "data.hold", low=1, integer=True, allowed="an integer >= 1 (samples)")
        total = n_samples if n_samples is not None else n_episodes * factor * n_steps
        if total > MAX_SAMPLES:
            key = "data.n_samples" if n_samples is not None else "data.n_episodes x data.n_steps"
            raise ConfigError(f"{key} asks for {int(total):,} samples per trial, above the limit of "
                              f"{int(MAX_SAMPLES):,} (memory): use fewer samples")
        duration = _number(cfg, "eval.duration", low=0, low_open=True, high=MAX_DURATION,
                           allowed=f"in (0, {MAX_DURATION:g}] (seconds)")
        _number(cfg, "eval.control_every", low=1, integer=True, allowed="an integer >= 1")
        system = _system(cfg)
        dt = float(system.dt)
        steps = round(duration / dt)  # the rollout's n_steps (stages.evaluate)
        if steps < 1:
            raise ConfigError(f"eval.duration must be at least one sample period of the {cfg.task.system} "
                              f"({dt:g} s), got {_get(cfg, 'eval.duration')!r}")
        starts = len(system.test_starts())
        if starts * (steps + 1) > MAX_ROLLOUT_SAMPLES:  # the arrays of sims.rollout: (starts, steps + 1, ...)
            raise ConfigError(f"eval.duration / the {cfg.task.system}'s sample period ({duration:g} s / {dt:g} s) "
                              f"asks for {starts} x {steps + 1:,} rollout samples, above the limit of "
                              f"{int(MAX_ROLLOUT_SAMPLES):,} (memory): use a shorter eval.duration or a longer "
                              "sample period (task.params.dt)")
    else:
        path = _get(cfg, "data.path")
        if path is None:
            raise ConfigError("data.path is required for task=from_dataset: "
                              "set it on the command line, e.g. data.path=FILE.parquet")
        from pipeline.data import shards

        if shards.is_sharded(str(path)):
            _shards_info(str(path))
            if _get(cfg, "model.accumulation") == pipeline.params.Accumulation.einsum:
                raise ConfigError(f"model.accumulation=einsum needs the data in memory, got shards "
                                  f"(data.path={path}): use model.accumulation=matmul (the default)")
        elif not Path(str(path)).expanduser().is_file():
            raise ConfigError(f"data.path must be an existing .parquet or .mcap file, got {path!r}")
        elif Path(str(path)).suffix.lower() not in (".parquet", ".mcap"):
            raise ConfigError(f"data.path must end in .parquet or .mcap, got {path!r}")
        _number(cfg, "eval.holdout_fraction", low=0, high=1, high_open=True,
                allowed="in [0, 1) (share of episodes held out)")
        _mcap_keys(cfg)
    _number(cfg, "noise.level", low=0, high=MAX_NOISE,
            allowed=f">= 0 (noise variance / data variance, at most {MAX_NOISE:g})")
    _noise_on(cfg)
    _get(cfg, "model.sigma2"), _get(cfg, "model.w_min")  # the required ones first, in this order
    _number(cfg, "model.gamma", low=0, high=1, high_open=True, allowed="in [0, 1)")
    _number(cfg, "model.gamma_period", low=0, low_open=True, allow_none=True,
            allowed="null (per sample) or > 0 (seconds)")
    if _get(cfg, "model.initial_policy") is not None:
        raise ConfigError("model.initial_policy must be null (pi_0(y) = 0); "
                          "another initial policy needs the Python API (lwlspi.LWLSPI)")
    info = _data_info(_data_file(cfg)) if source == "dataset" \
        else _system_dims(system)  # the data read only once the settings are complete
    if info[3] is None:  # an .mcap's sample period: the grid's, when given (else known after the import)
        period = OmegaConf.select(cfg, "data.mcap.sample_period")
        if isinstance(period, int | float) and not isinstance(period, bool) and 0 < period < math.inf:
            info = (*info[:3], float(period))
    check_model(cfg, *info)
    _booleans(cfg)
    _no_effect(cfg, source)
    check_paths(cfg)


_DIMS: dict[tuple, tuple[int | None, int | None, tuple | None, float | None]] = {}
_READ_WARNINGS: dict[tuple, list[str]] = {}  # the reader's warnings of each file read ("Category: message")


def _data_file(cfg: DictConfig) -> Path:
    """A from_dataset run's data.path, as the checks read it."""
    return Path(str(_get(cfg, "data.path"))).expanduser().resolve()


def _file_key(path: Path) -> tuple:
    """What a read of the file is cached under: its path, size and modification time."""
    st = path.stat()
    return str(path), st.st_size, st.st_mtime_ns



def data_dims(path: Path) -> tuple[int | None, int | None]:
    """(n_obs, n_act) of a user's file, read and validated right away, so bad data is refused
    before any stage runs (a .parquet is read whole, as the load stage would; an .mcap only
    opened, its dimensions known after the import). Raises ConfigError with the file's problem."""
    return _data_info(path)[:2]


def _shards_info(spec: str) -> tuple[int, int, tuple, float]:
    """`_data_info` of a folder or glob of Parquet shards, from their footers alone (every
    shard's rows are checked by the load_shards stage). Raises ConfigError: nothing matches,
    a shard is no dataset file, or the shards' schemas differ."""
    from pipeline.data import shards
    from pipeline.data.dataset import DatasetError

    try:
        meta = shards.inspect(shards.shard_paths(spec))
    except DatasetError as e:
        raise ConfigError("data.path must be an existing .parquet or .mcap file, or a folder or glob of "
                          f"dataset shards: {' '.join(str(e).split())}") from None
    if not int(meta.get("n_rows", 1)):
        raise ConfigError(f"data.path {spec!r}: the shards hold no transitions: point at the shards "
                          "that have them")
    b = meta["action_bounds"]
    return (int(meta["n_obs"]), int(meta["n_act"]),
            (np.asarray(b["low"], dtype=float).tolist(), np.asarray(b["high"], dtype=float).tolist()),
            float(meta["sample_period"]))


def _fittable(path: Path, ds) -> None:
    """The learner's arrays within what LWLSPI takes (lwlspi.model.MAX_ABS_VALUE: beyond it the
    quadratic features' sums overflow), said before any stage; the file format allows more."""
    from lwlspi.model import MAX_ABS_VALUE

    for name, a in zip(("observation", "action", "next_observation", "cost"), ds.arrays()[:4], strict=True):
        big = np.flatnonzero(np.abs(a.reshape(a.shape[0], -1)).max(axis=1) > MAX_ABS_VALUE)
        if big.size:
            raise ConfigError(f"data.path {str(path)!r}: column {name!r} holds values beyond +-{MAX_ABS_VALUE:g} "
                              f"(first at row {int(big[0])}, {big.size} rows), which LWLSPI cannot fit (its "
                              "quadratic features' sums overflow float64): rescale that signal (other units) "
                              "or drop those rows")


def _data_info(path: Path) -> tuple[int | None, int | None, tuple | None, float | None]:
    """`data_dims`, the file's action bounds and its sample period (Nones for an .mcap: known
    after the import)."""
    from pipeline.data import shards
    from pipeline.data.dataset import DatasetError, read_dataset

    if shards.is_sharded(str(path)):
        return _shards_info(str(path))
    key = _file_key(path)
    if key not in _DIMS:
        try:
            if path.suffix.lower() == ".parquet":
                with warnings.catch_warnings(record=True) as caught:  # kept for the run's log
                    warnings.simplefilter("always")
                    ds = read_dataset(path)
                _READ_WARNINGS[key] = [f"{w.category.__name__}: {w.message}" for w in caught]
                for w in caught:
                    _reissue(w)
                if len(ds) == 0:
                    raise ConfigError(f"data.path {str(path)!r} holds no transitions: point at the "
                                      "file that has them")
                _fittable(path, ds)
                low, high = ds.action_bounds
                _DIMS[key] = (ds.n_obs, ds.n_act, (np.asarray(low, dtype=float).tolist(),
                                                   np.asarray(high, dtype=float).tolist()),
                              float(ds.metadata["sample_period"]))
            else:
                from pipeline.data.mcap_io import read_mcap_metadata

                read_mcap_metadata(path)
                _DIMS[key] = (None, None, None, None)
        except DatasetError as e:
            raise ConfigError(" ".join(str(e).split())) from None
    return _DIMS[key]


def _reissue(w: warnings.WarningMessage) -> None:
    """A caught warning said as it would have been: at its own file and line, in the registry of
    its module, so that Python's default filter still shows it once (a later read of the same
    file, by the load stage, is not shown again)."""
    import sys

    module = next((m for m in list(sys.modules.values()) if getattr(m, "__file__", None) == w.filename), None)
    registry = module.__dict__.setdefault("__warningregistry__", {}) if module is not None else None
    warnings.warn_explicit(w.message, w.category, w.filename, w.lineno,
                           module=module.__name__ if module is not None else None, registry=registry)


def data_warnings(cfg: DictConfig) -> list[str]:
    """The warnings the reader gave for a run's data file in this process ("Category: message":
    what it assumed, e.g. a plain Parquet file's sample period and bounds), for the run's log."""
    if OmegaConf.select(cfg, "task.name") != "from_dataset" or OmegaConf.select(cfg, "data.path") is None:
        return []
    try:
        return list(_READ_WARNINGS.get(_file_key(_data_file(cfg)), []))
    except OSError:
        return []


def _noise_on(cfg: DictConfig) -> None:
    """noise.on: y, j or both (a list; one name alone too), as pipeline.data.noise takes it."""
    from pipeline.data.noise import NOISE_ON, check_on
    from pipeline.params import plain

    if "on" not in _get(cfg, "noise"):  # (noise_params' default: both)
        return
    value = plain(_get(cfg, "noise.on"))
    names = [value] if isinstance(value, str) else value
    try:
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ValueError
        check_on(names)
    except ValueError:
        raise ConfigError(f"noise.on must be a non-empty list of {' and '.join(NOISE_ON)} (what gets the "
                          f"noise), got {value!r}: e.g. noise.on=[y] or noise.on=[y,j]") from None


def _booleans(cfg: DictConfig) -> None:
    """Switches that must be real booleans (a YAML `no` or `off` is a string here, not False)."""
    for key in ("eval.per_iteration", "eval.save_rollouts", "data.export"):
        value = _get(cfg, key)
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")


def model_booleans() -> tuple[str, ...]:
    """The model.* switches typed bool (pipeline.params.LWLSPIConfig)."""
    import dataclasses

    from pipeline.params import LWLSPIConfig

    return tuple(f"model.{f.name}" for f in dataclasses.fields(LWLSPIConfig) if f.type in (bool, "bool"))


def boolean_value(key: str, value, where: str = "") -> None:
    """A boolean model switch given as text or a number (yes/no/on/off/1/0, which the typed node
    would read as a boolean, and the run table record as given): refused, as eval.* are.
    An interpolation (${...}) is left to the typed node."""
    if isinstance(value, bool) or (isinstance(value, str) and "${" in value):
        return
    raise ConfigError(f"{where}{key} must be true or false, got {value!r}: write {key}=true or {key}=false")


def check_boolean_overrides(overrides: Sequence[str]) -> None:
    """`boolean_value` of each command-line override of a boolean model switch."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    keys = model_booleans()
    for text in overrides:
        if str(text).startswith("~") or not override_keys([text]) & set(keys):
            continue
        try:
            value = OverridesParser.create().parse_override(str(text)).value()
        except OverrideParseException:
            continue  # (the precheck names a malformed override)
        boolean_value(next(iter(override_keys([text]))), value)


# Keys that only one kind of task reads, with their defaults: a changed value on the other kind
# would be silently ignored, so it is refused.
_ONLY = {"dataset": {"eval.holdout_fraction": 0.2, "data.path": None, "data.mcap": {}},
         "simulator": {"data.episodes_factor": 1, "data.n_samples": None, "eval.control_every": 1,
                       "eval.per_iteration": False, "eval.save_rollouts": True, "data.export": True,
                       "task.params": {}}}  # (a simulated task's system checks its own params)


# Keys of the simulated tasks whose value is the task's own (task=from_dataset: null, none read)
_TASK_OWN = ("data.n_episodes", "data.n_steps", "data.hold", "eval.duration")


def _no_effect(cfg: DictConfig, source: str) -> None:
    if source == "dataset":
        for key in _TASK_OWN:
            value, own = OmegaConf.select(cfg, key), OmegaConf.select(cfg, "task." + key)
            if value != own:
                why = ("every episode of data.path is used" if key.startswith("data.") else
                       "there is no simulator to run the policy on")
                raise ConfigError(f"{key} has no effect on task={_get(cfg, 'task.name')} (it is read "
                                  f"by the simulated tasks; {why}), got {value!r}: remove it")
    for kind, keys in _ONLY.items():
        if kind == source:
            continue
        for key, default in keys.items():
            value = OmegaConf.select(cfg, key, default=default)
            if value != default:
                task = _get(cfg, "task.name")
                raise ConfigError(f"{key} has no effect on task={task} (it is read by "
                                  f"{'task=from_dataset' if kind == 'dataset' else 'the simulated tasks'}), "
                                  f"got {value!r}: remove it")


def check_paths(cfg: DictConfig) -> None:
    """paths.out (and the folders under it) usable, and every name that becomes a file or folder
    name safe: nothing is written outside paths.out because of a name."""
    import os

    from pipeline.paths import safe_name

    out = _get(cfg, "paths.out")
    if out is None or not str(out).strip():
        raise ConfigError("paths.out must be a folder, got an empty value: set e.g. paths.out=/scratch/me "
                          "or leave it out (default: the project root)")
    root = Path(str(out)).expanduser().resolve()
    if root == Path(root.anchor):
        raise ConfigError(f"paths.out must not be the file-system root, got {out!r}: use a folder of its own")
    for key in ("paths.out", "paths.cache", "paths.datasets", "paths.reports", "paths.runs"):
        folder = Path(str(_get(cfg, key))).expanduser().resolve()
        if folder == Path(folder.anchor):
            raise ConfigError(f"{key} must not be the file-system root, got {_get(cfg, key)!r}: "
                              "leave it out (default: under paths.out) or use a folder of its own")
        probe = folder
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if probe.exists() and not probe.is_dir():
            raise ConfigError(f"{key} must be a folder, but {probe} is a file: choose another folder")
        if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
            raise ConfigError(f"{key} is not writable ({probe}): point it to a folder you can write")
        if probe.exists():
            try:
                st = os.statvfs(probe)
            except OSError:
                st = None
            if st is not None and st.f_flag & os.ST_RDONLY:
                raise ConfigError(f"{key} is on a read-only file system ({probe}): point it to a writable folder")
            if probe != folder:  # a folder to be created: try one (os.access says yes to root, even in /proc)
                import tempfile

                try:
                    os.rmdir(tempfile.mkdtemp(dir=probe, prefix=".lwlspi-probe-"))
                except OSError as e:
                    raise ConfigError(f"{key} cannot be created in {probe} ({e.strerror}): point it to a "
                                      "folder you can write") from None
    try:
        for key in ("name", "experiment"):
            value = OmegaConf.select(cfg, key)
            if value is not None:
                safe_name(str(value), key)
        safe_name(str(_get(cfg, "task.name")), "task.name")
    except ValueError as e:
        raise ConfigError(str(e)) from None


# ---------------------------------------------------------------------------------------------
# Multi-task runs
# ---------------------------------------------------------------------------------------------


def _plain(cfg: DictConfig) -> DictConfig:
    """An unresolved, writable copy (interpolations kept, so ${task.*} re-resolve per task)."""
    return OmegaConf.create(OmegaConf.to_container(cfg, resolve=False, structured_config_mode=SCMode.DICT_CONFIG))


def load_task(name: str) -> DictConfig:
    """The task node of conf/task/<name>.yaml (the first config folder that has it). A task file
    with a defaults list (``defaults: [pendulum, _self_]``, a task of one's own built on the
    project's) is composed by Hydra, as ``python -m pipeline task=NAME`` composes it."""
    names = task_names()
    if name not in names:
        raise ConfigError(f"tasks[].task must be one of {', '.join(names)}, got {name!r}")
    node = _task_file(next(f / "task" / f"{name}.yaml" for f in config_folders()
                           if (f / "task" / f"{name}.yaml").is_file()))
    if "defaults" not in node:
        return node
    key = (tuple(config_folders()), name)
    if key not in _TASKS:
        _TASKS[key] = OmegaConf.to_container(compose([f"task={name}"]).task, resolve=False)
    return OmegaConf.create(_TASKS[key])


_TASKS: dict[tuple, dict] = {}  # the composed task nodes of task files with a defaults list
_TASK_FILES: dict[tuple, dict] = {}  # (path, its bytes) -> the file's YAML, parsed once


def _task_file(path: Path) -> DictConfig:
    """A task file's node, a fresh copy each call; the YAML is parsed again only when the file's
    bytes changed (a report checks every run's tasks, and parsing was a fifth of the check)."""
    key = (str(path), path.read_bytes())
    if key not in _TASK_FILES:
        _TASK_FILES[key] = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    return OmegaConf.create(_TASK_FILES[key])


# The keys set on the command line of each config composed by `compose` (by id, dropped with the
# config); under a Hydra app they are Hydra's task overrides.
_CLI_KEYS: dict[int, frozenset[str]] = {}


def _set_command_line(cfg: DictConfig, overrides: Sequence[str]) -> None:
    """Record the keys of `overrides` as cfg's command line (`command_line_keys`), for as long as cfg lives."""
    _CLI_KEYS[id(cfg)] = override_keys(overrides)
    weakref.finalize(cfg, _CLI_KEYS.pop, id(cfg), None)


def override_keys(overrides) -> frozenset[str]:
    """The dotted keys of overrides such as 'model.gamma=0.5', '+data.mcap.x=1', '~key'."""
    return frozenset(str(o).split("=", 1)[0].lstrip("+~") for o in overrides)


def command_line_keys(cfg: DictConfig) -> frozenset[str]:
    """The keys the user set on the command line (or in `compose`'s overrides) for cfg."""
    if id(cfg) in _CLI_KEYS:
        return _CLI_KEYS[id(cfg)]
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return override_keys(HydraConfig.get().overrides.task)
    return frozenset()


_ABSENT = object()


def _set_or_delete(cfg: DictConfig, key: str, value) -> None:
    """cfg's dotted `key` set to `value`; with _ABSENT (a ~key of the command line), removed."""
    if value is not _ABSENT:
        OmegaConf.update(cfg, key, value, merge=False, force_add=True)
        return
    *parents, leaf = key.split(".")
    node = OmegaConf.select(cfg, ".".join(parents)) if parents else cfg
    if isinstance(node, DictConfig) and leaf in node:
        del node[leaf]


def expand_tasks(cfg: DictConfig) -> list[tuple[str, DictConfig]]:
    """The (label, single-task config) pairs of a run, in order.

    With ``tasks: null`` that is the config itself, labelled by ``name`` or the task name. With
    a ``tasks`` list (e.g. +experiment=table1) each entry ``{task, label, overrides}`` gives a
    copy whose ``task`` node is loaded from conf/task/<task>.yaml and whose dotted
    ``overrides`` (``["data.n_episodes=35"]``) are merged on top. Values the user set on the
    command line (e.g. model.gamma=0.5) apply to every entry and win over an entry's own
    override of the same key (``task.*`` keys too: they are set on each entry's own task); the
    ``${task.*}`` defaults of the data/model/eval groups re-resolve per task. A ``task=`` choice
    on the command line has no effect beside a tasks list, and is refused.
    """
    cli = command_line_keys(cfg)
    base = _plain(cfg)
    entries = base.get("tasks")
    if entries is None:
        label = base.get("name") or _get(cfg, "task.name")
        return [(str(label), base)]
    if not isinstance(entries, (ListConfig, list)) or len(entries) == 0:
        raise ConfigError("tasks must be null or a non-empty list of {task: NAME, label: TEXT, overrides: [...]}")
    if "task" in cli:
        raise ConfigError(f"task={_get(cfg, 'task.name')} has no effect: this run's tasks list (experiment "
                          f"{base.get('experiment')!r}) names the task of each entry; drop task=, or "
                          f"add tasks=null to run that task alone")
    task_keys = sorted(k for k in cli if k.startswith("task."))  # re-applied over each entry's task
    out = []
    for i, entry in enumerate(entries):
        if isinstance(entry, str):
            entry = OmegaConf.create({"task": entry})
        if not isinstance(entry, DictConfig) or "task" not in entry:
            raise ConfigError(f"tasks[{i}] must be a mapping with a 'task' key, got {entry!r}")
        one = _plain(base)
        one.tasks = None
        one.task = load_task(str(entry.task))
        overrides = entry.get("overrides") or []
        if not isinstance(overrides, (ListConfig, list)):
            raise ConfigError(f"tasks[{i}].overrides must be a list of 'key=value' strings")
        for text in overrides:
            if "=" not in str(text):
                raise ConfigError(f"tasks[{i}].overrides: expected 'key=value', got {text!r}")
        label = str(entry.get("label") or entry.task)
        own = [str(t) for t in overrides if override_keys([t]) - cli]  # the command line wins
        one = _entry_overrides(one, own, f"tasks[{i}] (label {label})")
        for key in task_keys:  # the command line's task.* values, set on the entry's own task
            _set_or_delete(one, key, OmegaConf.select(base, key, default=_ABSENT))
        try:
            from pipeline.paths import safe_name

            safe_name(label, f"tasks[{i}].label")
        except ValueError as e:
            raise ConfigError(str(e)) from None
        one.name = label
        out.append((label, one))
    labels = [label for label, _ in out]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"tasks: labels must be unique, got {labels}")
    return out


def _entry_overrides(one: DictConfig, overrides: list[str], where: str) -> DictConfig:
    """`one` with a tasks entry's overrides ('key=value', or '+key=value' as on the command line)
    merged on top. A key the entry's config does not have (a misspelt ``model.gama``) or a value
    its type refuses is one line naming the entry, the override and the keys or values allowed.
    (Empty mappings, task.params and data.mcap, take new keys: their readers check them.)"""
    for text in overrides:
        key, _, value = text.partition("=")
        dotted = f"{key.strip().lstrip('+')}={value}"
        patch = OmegaConf.from_dotlist([dotted])
        name = dotted.split("=", 1)[0]
        if name in model_booleans():  # (read as YAML, as the experiment file: no/off are booleans there)
            boolean_value(name, OmegaConf.to_container(patch, resolve=False)["model"][name.split(".")[1]],
                          f"{where}: overrides {text!r}: ")
        found = unknown_key(OmegaConf.to_container(patch, resolve=False),
                            OmegaConf.to_container(one, resolve=False), open_empty=True)
        if found:
            bad, known = found
            parent = bad.rpartition(".")[0]
            raise ConfigError(f"{where}: overrides {text!r}: {bad} is not a key of {parent or 'the config'}; "
                              f"the keys are {', '.join(sorted(known))}: fix the experiment's tasks entry")
        try:
            one = OmegaConf.merge(one, patch)
        except OmegaConfBaseException as e:
            raise ConfigError(f"{where}: overrides {text!r}: {str(e).splitlines()[0]}: fix the experiment's "
                              "tasks entry") from None
    return one


def run_tasks(config: DictConfig, overrides: Sequence[str] = ()) -> list[tuple[str, DictConfig]]:
    """`expand_tasks` of a run's saved config, its command line `overrides` (the run folder's
    .hydra/overrides.yaml) winning over a task entry's own overrides, as they did in the run."""
    cfg = OmegaConf.create(OmegaConf.to_container(config, resolve=False))
    _set_command_line(cfg, [str(o) for o in overrides])
    return expand_tasks(cfg)


def check(cfg: DictConfig) -> list[tuple[str, DictConfig]]:
    """Expand and validate every task of a run; the pairs of `expand_tasks`."""
    pairs = expand_tasks(cfg)
    listed = cfg.get("tasks") is not None  # (a tasks list: the line names the entry)
    for label, one in pairs:
        try:
            validate(one)
        except ConfigError as e:
            if not listed:
                raise
            raise ConfigError(f"tasks entry {label}: {e}") from None
    return pairs


# ---------------------------------------------------------------------------------------------
# Composition without the command line (tests, notebooks, pipeline.report.reproduce)
# ---------------------------------------------------------------------------------------------


def compose(overrides: Sequence[str] = (), hydra: bool = False) -> DictConfig:
    """The config of ``python -m pipeline <overrides>``, composed with Hydra's compose API.

    Hydra's own keys are left out (no run folder is chosen), unless `hydra` (then they are under
    ``hydra``, e.g. an experiment's ``hydra.sweeper.params``); pass the result to
    `pipeline.run_experiment(cfg, run_dir=...)`. The configs are SOURCE's (conf/ unless the
    command line gave --config-name, --config-path or --config-dir), or a running Hydra app's.
    """
    from hydra import compose as _compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    try:
        if GlobalHydra.instance().is_initialized():
            app = _running_app()
            name = app.job.config_name if app is not None else SOURCE.name
            cfg = _compose(config_name=name, overrides=list(overrides), return_hydra_config=hydra)
        else:
            given, primary = list(overrides), SOURCE.folder or CONF_DIR
            if SOURCE.extra is not None:  # --config-dir: searched after the primary folder, as Hydra does
                if not (primary / f"{SOURCE.name}.yaml").is_file() and (SOURCE.extra / f"{SOURCE.name}.yaml").is_file():
                    # the primary config itself is in --config-dir (-cd DIR -cn NAME): start there,
                    # with the primary folder on the search path for what it composes
                    primary, extra = SOURCE.extra, primary
                else:
                    extra = SOURCE.extra
                given = _with_search_path(given, extra)
            with initialize_config_dir(config_dir=str(primary), version_base="1.3"):
                cfg = _compose(config_name=SOURCE.name, overrides=given, return_hydra_config=hydra)
        _set_command_line(cfg, overrides)
        return cfg
    except (HydraException, OmegaConfBaseException) as e:
        raise ConfigError(_override_hint(e, overrides) or composition_error(e)) from None
    except yaml.YAMLError as e:  # a config file (an experiment of one's own) that is not YAML
        mark = getattr(e, "problem_mark", None)
        where = f"{mark.name}, line {mark.line + 1}" if mark is not None else "a config file"
        raise ConfigError(f"{where}: not valid YAML ({getattr(e, 'problem', None) or e}): "
                          "fix the file (see conf/experiment/*.yaml for examples)") from None


def _with_search_path(overrides: list[str], folder: Path) -> list[str]:
    """overrides with `folder` first in hydra.searchpath (where Hydra puts --config-dir)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    quote = lambda p: "'" + p.replace("\\", "\\\\").replace("'", "\\'") + "'"  # noqa: E731
    paths, rest = [f"file://{folder}"], []
    for text in overrides:
        if override_keys([text]) == {"hydra.searchpath"}:
            paths += [str(p) for p in OverridesParser.create().parse_override(text).value() or []]
        else:
            rest.append(text)
    return [*rest, f"hydra.searchpath=[{','.join(map(quote, paths))}]"]


def _override_hint(e: BaseException, overrides: Sequence[str]) -> str | None:
    """One line with the fix for an override of a key or group the config does not have, which
    Hydra's message leaves out: the keys there are (model.gama=0.5), or the '+' to add to an open
    mapping (task.params.m=2) or to the defaults list (experiment=fig3). None for other errors."""
    text = str(e)
    add = re.search(r"To append to your (config|default list) use (\S+)", text)
    missing = re.match(r"Could not override '([^']+)'", text)
    if add is None or missing is None:
        return None
    key, plus = missing.group(1), add.group(2)
    if add.group(1) == "default list":
        return (f"{key} is not in the defaults list ({key} is an optional group, added with +): write {plus} "
                f"(the options: {', '.join(group_options(key)) or 'none'})")
    parent = key.rpartition(".")[0]
    rest = [o for o in overrides if override_keys([o]) != {key}  # (and what adds to the same mapping)
            and not (str(o).startswith("+") and next(iter(override_keys([o]))).startswith(f"{parent}."))]
    try:
        base = compose(rest)
    except ConfigError:
        return None
    node = OmegaConf.select(base, parent) if parent else base
    if not isinstance(node, DictConfig):
        return None
    if len(node) == 0:  # task.params, data.mcap: they take new keys, with +
        return f"{key} is not in the config: {parent} takes new keys with +: write {plus}"
    return _not_a_key(key, node, OmegaConf.select(base, "task.name"))


def composition_error(e: BaseException) -> str:
    """One line from Hydra's or OmegaConf's error when a config does not compose: the key, what
    was wrong and the override that caused it."""
    cause = e.__cause__ if isinstance(e.__cause__, OmegaConfBaseException) else e
    lines = [x.strip() for x in str(cause).splitlines() if x.strip()]
    key = next((x.split(":", 1)[1].strip() for x in lines if x.startswith("full_key:")), None)
    what = lines[0] if lines else type(cause).__name__
    if what.endswith("raised while composing config:") and len(lines) > 1:  # a file's own error
        what = f"{lines[1]} ({what.split(':', 1)[0]})"  # "Key 'x' not in ... (In 'experiment/y')"
    where = str(e).splitlines()[0] if cause is not e else ""
    where = where.removeprefix("Error merging override ").strip()
    if where.startswith("Could not override "):  # (the key, named already)
        where = ""
    text = f"{key}: {what}" if key else what
    if where and where != what:
        text += f" (from {where})"
    return text + " (see conf/ and docs/pipeline.md for the allowed values)"


def to_yaml(cfg: DictConfig) -> str:
    """The resolved config as YAML (what a run folder keeps)."""
    return OmegaConf.to_yaml(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True), sort_keys=False)
