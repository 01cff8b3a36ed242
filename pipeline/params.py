"""Config -> stage parameters: the config subtree each stage reads, typed, as hashed into its key.

The model node of the config is typed by `LWLSPIConfig` (a Hydra structured config: a
misspelt switch or a value of the wrong type is refused when the config is composed), and it
is the constructor: `make_model` builds `lwlspi.LWLSPI` from it with nothing translated by
hand but the discount (gamma per `gamma_period` seconds -> per sample) and the default action
bounds.

Seeds: trial i of a run with ``seed = s`` uses ``SeedSequence(s, spawn_key=(i, stage))``
(the same as ``SeedSequence(s).spawn(i + 1)[i].spawn(stage + 1)[stage]``), so one trial can
be re-run alone, by any launcher, in any order, with the same bytes.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import Any

import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

# =============================================================================================
# The model config: every switch of lwlspi.LWLSPI, typed
# =============================================================================================


class PolicyImprovement(enum.Enum):
    box = "box"    # the exact minimiser of the local quadratic inside [u_min, u_max]
    clip = "clip"  # the paper's unconstrained (18), clipped


class Singular(enum.Enum):
    lstsq = "lstsq"  # minimum-norm solution where A_k is rank deficient
    solve = "solve"


class Accumulation(enum.Enum):
    matmul = "matmul"
    einsum = "einsum"


class SelectIterate(enum.Enum):
    last = "last"        # the last iterate (Algorithm 1)
    train = "train"      # the iterate with the smallest Bellman residual on the data
    heldout = "heldout"  # the same on held-out transitions


class Evaluation(enum.Enum):
    local = "local"      # each model's own LSTD (13)
    blended = "blended"  # the blended successor value in the TD target


class ObsScale(enum.Enum):
    std = "std"  # observations standardised before the receptive fields are placed


@dataclass
class LWLSPIConfig:
    """``model``: the hyper-parameters of lwlspi.LWLSPI (docs/lwlspi.md), defaults = Algorithm 1.

    sigma2, w_min, gamma and gamma_period default to the task file's values (conf/task/).
    """

    sigma2: Any = MISSING           # squared width of the weights; a number or one per obs. dimension
    w_min: float = MISSING          # a new local model wherever no model is activated above w_min
    gamma: float = MISSING          # discount factor, in [0, 1)
    gamma_period: float | None = None  # seconds gamma applies to; null = per sample
    max_iter: int = 20
    tol: float = 1e-6
    ridge: float = 1e-8
    policy_improvement: PolicyImprovement = PolicyImprovement.box
    initial_policy: Any = None      # null = pi_0(y) = 0 (another needs the Python API)
    u_min: Any = None               # null = the system's (or the dataset's) action bounds
    u_max: Any = None
    normalise_weights: bool = True
    min_weight: float | None = None
    singular: Singular = Singular.lstsq
    rcond: float = 1e-10
    accumulation: Accumulation = Accumulation.matmul
    stop_on_cycle: bool = False
    damping: float = 0.0
    select_iterate: SelectIterate = SelectIterate.last
    holdout_fraction: float = 0.2
    obs_scale: ObsScale | None = None
    evaluation: Evaluation = Evaluation.local
    on_divergence: str = "fallback"  # fallback | raise ("raise" cannot be an Enum name; lwlspi checks it)
    max_memory: Any = "2GB"         # null (one pass in memory), bytes, or a size such as "2GB"
    n_jobs: int = 1                 # threads over chunks; the same bytes for every n_jobs
    spill_dir: str | None = "auto"  # chunked path: keep the weights the memory cache cannot hold in a file here ("auto": the temp folder, if on a disk with room; null: recompute them)
    mirror: Any = None  # [S_y, S_u] signs (+1/-1, ints or floats): a known reflection symmetry; fit on the data + mirror images (2x fit time)


# The switches passed to LWLSPI as they are (the others are converted in model_params). n_jobs
# and spill_dir change how fast, never what (the partial sums are added in chunk order; spilled
# weights are the same bytes): execution settings, kept out of the stage's key (`execution_params`).
_CONVERTED = ("gamma", "gamma_period", "u_min", "u_max", "initial_policy")
EXECUTION = ("n_jobs", "spill_dir")
# Switches added after results were cached: left out of the fit's key while off (None).
AT_DEFAULT_NOT_KEYED = ("mirror",)
SWITCHES = tuple(f.name for f in dataclasses.fields(LWLSPIConfig) if f.name not in _CONVERTED + EXECUTION)

ConfigStore.instance().store(group="model", name="lwlspi_schema", node=LWLSPIConfig)


# =============================================================================================
# Helpers
# =============================================================================================


def plain(node) -> Any:
    """A config node as plain Python values (resolved); other values as they are."""
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True, enum_to_str=True)
    if isinstance(node, enum.Enum):
        return node.value
    return node


def floats(value):
    """None, a float, or a list of floats."""
    if value is None:
        return None
    value = plain(value)
    return [float(v) for v in value] if isinstance(value, list) else float(value)


def seed_for(seed: int, trial: int, stage: str) -> np.random.SeedSequence:
    """The SeedSequence of one stage of one trial."""
    return np.random.SeedSequence(int(seed), spawn_key=(int(trial), SEED_STAGE[stage]))


# The stage index in a trial's spawn key (trial, stage).
SEED_STAGE = {"generate": 0, "noise": 1, "split": 2}


def seed_doc(ss: np.random.SeedSequence) -> dict:
    """A SeedSequence as plain JSON (what a stage's params hold)."""
    return {"entropy": int(ss.entropy), "spawn_key": [int(k) for k in ss.spawn_key]}


def seed_from_doc(doc: dict) -> np.random.SeedSequence:
    return np.random.SeedSequence(int(doc["entropy"]), spawn_key=tuple(int(k) for k in doc["spawn_key"]))


# =============================================================================================
# Stage parameters
# =============================================================================================


def system_params(cfg: DictConfig) -> dict:
    return {"system": str(cfg.task.system), "params": plain(cfg.task.params) or {}}


def data_params(cfg: DictConfig) -> dict:
    """The babbling's size: the effective number of trajectories (so 5 x factor 7 and 35 x factor
    1 share a cache entry), or, where data.n_samples sets the size, the effective number of
    samples (n_samples x factor: Table I's 7-fold data of the swing door) and no n_episodes,
    which then changes nothing (so it keys nothing)."""
    d = cfg.data
    factor = int(d.episodes_factor)
    if d.n_samples is None:
        return {"n_episodes": int(d.n_episodes) * factor, "n_steps": int(d.n_steps), "hold": int(d.hold),
                "n_samples": None}
    return {"n_episodes": None, "n_steps": int(d.n_steps), "hold": int(d.hold),
            "n_samples": int(d.n_samples) * factor}


def noise_params(cfg: DictConfig) -> dict:
    """{"level"} and, only when noise.on is not both y and j, {"on"} (so the default's key is
    the one it always had)."""
    from pipeline.data.noise import NOISE_ON, check_on

    out = {"level": float(cfg.noise.level)}
    on = check_on(plain(cfg.noise.get("on", list(NOISE_ON))))
    if on != tuple(sorted(NOISE_ON)):
        out["on"] = list(on)
    return out


def eval_params(cfg: DictConfig) -> dict:
    e = cfg.eval
    return {"duration": float(e.duration), "control_every": int(e.control_every),
            "per_iteration": bool(e.per_iteration), "save_rollouts": bool(e.save_rollouts)}


def model_params(cfg: DictConfig, dt: float) -> dict:
    """The LWLSPI arguments of ``cfg.model`` for data sampled every dt seconds.

    gamma is the discount per gamma_period seconds; the learner gets the per-sample
    ``gamma_sample = gamma ** (dt / gamma_period)`` (gamma itself when gamma_period is null).
    Raises pipeline.config.ConfigError, naming gamma_period, when that rounds to 1.
    """
    m = cfg.model
    gamma, period = float(m.gamma), None if m.gamma_period is None else float(m.gamma_period)
    gamma_sample = gamma if period is None else gamma ** (dt / period)
    if period is not None and 0 <= gamma < 1 <= gamma_sample:
        from pipeline.config import ConfigError

        raise ConfigError(f"model.gamma_period must be short enough for a discount per sample below 1, got "
                          f"{period:g} s: gamma ** (dt / gamma_period) = {gamma:g} ** ({dt:g} s / {period:g} s) "
                          "rounds to 1.0; use a shorter model.gamma_period (seconds) or null (gamma per sample)")
    switches = {name: plain(getattr(m, name)) for name in SWITCHES}
    for name in AT_DEFAULT_NOT_KEYED:  # switches added later: absent at their default, so old keys hold
        if switches[name] is None:
            del switches[name]
    switches["sigma2"] = floats(switches["sigma2"])
    if switches.get("mirror") is not None:  # signs as floats, so [[1, -1], [-1]] is keyed as [[1.0, -1.0], [-1.0]]
        switches["mirror"] = [floats(part) for part in switches["mirror"]]  # (its form: config._mirror)
    return {"gamma": gamma, "gamma_period": period, "dt": float(dt), "gamma_sample": gamma_sample,
            "u_min": floats(m.u_min), "u_max": floats(m.u_max), "switches": switches}


def execution_params(cfg: DictConfig) -> dict:
    """The model settings that change how fast a fit runs but not what it gives (not hashed)."""
    return {name: plain(getattr(cfg.model, name)) for name in EXECUTION}


def make_model(params: dict, bounds: tuple, execution: dict | None = None) -> Any:
    """lwlspi.LWLSPI from `model_params` (and `execution_params`); bounds = the data's
    (u_min, u_max), used where the config leaves them null."""
    from lwlspi import LWLSPI

    u_min = bounds[0] if params["u_min"] is None else params["u_min"]
    u_max = bounds[1] if params["u_max"] is None else params["u_max"]
    return LWLSPI(gamma=params["gamma_sample"], u_min=u_min, u_max=u_max, initial_policy=None,
                  **params["switches"], **(execution or {}))
