"""``python -m pipeline``: the Hydra entry point, a thin wrapper around `run_experiment`.

    python -m pipeline                                  # the pendulum, paper settings, 20 trials
    python -m pipeline task=door_push trials=5
    python -m pipeline -m noise.level=0,0.05,0.1 launcher=joblib
    python -m pipeline task=from_dataset data.path=FILE.parquet model.sigma2=0.125 model.w_min=0.03 model.gamma=0.85
    python -m pipeline +experiment=table1 --dry-run     # the stages that would run, and those cached

See docs/pipeline.md.
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

import argparse
import contextlib
import itertools
import logging
import os
import re
import signal
import sys
import time
from pathlib import Path
from typing import NoReturn

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from pipeline import config as _config
from pipeline.paths import CONF_DIR

DRY_RUN = "--dry-run"

# Hydra's command-line flags (as `python -m pipeline --hydra-help` lists them) and ours, parsed
# here so that the precheck composes what Hydra will: the same overrides, config and mode.
FLAGS = [
    (("--help", "-h"), {"action": "store_true"}),
    (("--hydra-help",), {"action": "store_true"}),
    (("--version",), {"action": "store_true"}),
    (("--cfg", "-c"), {"choices": ["job", "hydra", "all"]}),
    (("--resolve",), {"action": "store_true"}),
    (("--package", "-p"), {}),
    (("--run", "-r"), {"action": "store_true"}),
    (("--multirun", "-m"), {"action": "store_true"}),
    (("--shell-completion", "-sc"), {"action": "store_true"}),
    (("--config-path", "-cp"), {}),
    (("--config-name", "-cn"), {}),
    (("--config-dir", "-cd"), {}),
    (("--experimental-rerun",), {}),
    (("--info", "-i"), {"nargs": "?", "const": "all",
                        "choices": ["all", "config", "defaults", "defaults-tree", "plugins", "searchpath"]}),
]
# Hydra's own commands, which run nothing of ours (they print, or re-run a pickled job): left to Hydra.
HYDRA_ONLY = ("help", "hydra_help", "version", "cfg", "info", "shell_completion", "experimental_rerun")


def _fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


class _Refused(ValueError):
    """A command line argparse cannot read (its message, without the usage lines)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _Refused(message)


def parse_command_line(argv: list[str]) -> argparse.Namespace:
    """The flags and the overrides (in any order: Hydra's own parser takes no flag after them)."""
    parser = _Parser(prog="python -m pipeline", add_help=False)
    parser.add_argument("overrides", nargs="*")
    parser.add_argument(DRY_RUN, action="store_true")
    for names, options in FLAGS:
        parser.add_argument(*names, **options)
    return parser.parse_intermixed_args(argv)


def hydra_argv(args: argparse.Namespace) -> list[str]:
    """The command line for Hydra: the flags first, then the overrides; without --dry-run."""
    out = []
    for names, options in FLAGS:
        value = getattr(args, names[0].lstrip("-").replace("-", "_"))
        if options.get("action") == "store_true":
            out += [names[0]] if value else []
        elif value is not None:
            out.append(f"{names[0]}={value}")
    return out + list(args.overrides)


def config_source(args: argparse.Namespace) -> _config.Source:
    """Where Hydra will read the configs: --config-name, --config-path (absolute, pkg://, or
    relative to this file, as Hydra takes it), --config-dir (searched after it)."""
    folder = extra = None
    if args.config_path is not None:
        path = args.config_path
        if path.startswith("pkg://"):
            import importlib.resources

            try:
                folder = Path(str(importlib.resources.files(path.removeprefix("pkg://").replace("/", "."))))
            except ModuleNotFoundError:
                _fail(f"--config-path {path}: no such package: give a folder or pkg://PACKAGE")
        else:
            folder = (Path(__file__).resolve().parent / path).resolve()
        if not (folder / f"{args.config_name or _config.CONFIG_NAME}.yaml").is_file():
            _fail(f"--config-path {path}: {folder} holds no {args.config_name or _config.CONFIG_NAME}.yaml: give "
                  f"the folder of the configs (absolute, or relative to {Path(__file__).resolve().parent})")
    if args.config_dir is not None:
        extra = Path(os.path.abspath(args.config_dir))
        if not extra.is_dir():
            _fail(f"--config-dir {args.config_dir}: no such folder ({extra}): give a folder of configs")
    return _config.Source(args.config_name or _config.CONFIG_NAME, folder, extra)


def jobs(overrides: list[str]) -> list[list[str]]:
    """The jobs of a command line: the cartesian product of its sweep overrides (a=1,2 b=x,y,
    choice(), range(), glob() of a config group's options), each as a list of plain overrides,
    as Hydra's basic sweeper forms them. Raises OverrideParseException (a malformed override)
    or ConfigError (a sweep the basic sweeper cannot enumerate)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import Glob
    from hydra.errors import HydraException

    choices = []
    for text, o in zip(overrides, OverridesParser.create().parse_overrides(overrides), strict=True):
        if not o.is_sweep_override():
            choices.append([text])
            continue
        key = o.get_key_element()
        if isinstance(o.value(), Glob):
            options = _config.group_options(o.key_or_group)
            if not options:
                raise _config.ConfigError(f"{text}: glob() picks among the options of a config group (task, "
                                          f"experiment, ...), and {o.key_or_group} is none: list the values")
            values = o.value().filter(options)
        else:
            try:
                values = list(o.sweep_string_iterator())
            except HydraException:
                raise _config.ConfigError(f"{text}: the basic sweeper runs comma lists, choice(), range() and "
                                          "glob(), not interval() (a sampling sweeper's): list the values") from None
        choices.append([f"{key}={v}" for v in values])
    return [list(job) for job in itertools.product(*choices)]


def _value(arg: str):
    """The value of one override as Hydra reads it (quotes and surrounding spaces gone, a list
    as a list); None for a deletion (~key) or an override Hydra's grammar cannot read."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    try:
        return OverridesParser.create().parse_override(arg).value()
    except OverrideParseException:
        return None


def _check_groups(job: list[str]) -> None:
    """A task or experiment that conf/ does not have, named with the ones it has."""
    for arg in job:
        key, eq, _ = arg.lstrip("+~").partition("=")
        if eq and key in ("task", "experiment"):
            names = _config.group_options(key)
            value = _value(arg)
            for v in value if isinstance(value, list) else [value]:  # (+experiment=[a,b]: options of a group)
                if str(v) not in names:
                    _fail(f"{key} must be one of {', '.join(names)}, got {v!r}")


def precheck(overrides: list[str], multirun: bool = False) -> list[tuple[list[str], int | None, DictConfig]]:
    """Validate every job of the command line before Hydra creates any folder or starts a job.

    Malformed overrides, unknown task/experiment names, a sweep without -m, values that do not
    compose (a misspelt switch, a wrong type, an unknown hydra.* key or launcher), and invalid
    values (`pipeline.config.check`) stop here with one line and exit status 2. Returns, per job,
    (its overrides, its number in a sweep or None, its composed config). (Hydra's own commands,
    --cfg, --help, ..., run no precheck.)
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    for arg in overrides:
        key, eq, value = arg.lstrip("+~").partition("=")
        try:
            arg.encode("utf-8")
        except UnicodeEncodeError:
            _fail(f"{key}: the value holds bytes that are not UTF-8 (a file name in another encoding?), "
                  "which Hydra cannot read: rename the file, or give a link to it with a UTF-8 name")
        if eq and key == "hydra.launcher.n_jobs" and "${" not in value \
                and not re.fullmatch(r"-?[1-9][0-9]*", value.strip()):  # (an interpolation: Hydra resolves it)
            _fail(f"hydra.launcher.n_jobs must be a whole number of parallel jobs, >= 1 (or -1: one per "
                  f"core), got {value!r}")
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
        multirun = multirun or any(o.key_or_group == "hydra.mode"
                                   and str(o.value()) in ("MULTIRUN", "RunMode.MULTIRUN") for o in parsed)
        if not multirun:  # a config file may set it (an experiment's `hydra: {mode: MULTIRUN}`)
            multirun = _config_mode([o.input_line for o in parsed if not o.is_sweep_override()]) == "MULTIRUN"
        sweep = next((o for o in parsed if o.is_sweep_override()), None)
        if sweep is not None and not multirun:
            _fail(f"{sweep.input_line} is a sweep: add -m to run one job per value (a list is written "
                  "key=[a,b], a string key='a,b')")
        bad = next((o for o in parsed if o.is_sweep_override() and o.is_hydra_override()), None)
        if bad is not None:  # (Hydra refuses it too)
            _fail(f"{bad.input_line}: Hydra's own settings cannot be swept: give one value")
        todo = jobs(overrides)
        for job in todo:
            _check_groups(job)
        fixed = [o.input_line for o in parsed if not o.is_sweep_override()]
        if multirun:  # an experiment's own sweep, as Hydra runs it (its values checked as well)
            own = _sweeper_overrides(fixed, overrides)
            if any(o.is_sweep_override() and _config.group_options(o.key_or_group) for o in parsed):
                _dropped_grids(todo, own, overrides)
            todo = jobs(overrides + own)
            for job in todo:
                _check_groups(job)
        else:
            _grid_without_m(fixed, overrides)
    except OverrideParseException as e:
        _fail(_parse_error(overrides, e))
    except _config.ConfigError as e:
        _fail(str(e))
    except (ValueError, AssertionError, AttributeError, TypeError) as e:  # Hydra's own, on odd overrides (=5)
        _fail(f"the command line does not compose: {str(e).splitlines()[0] if str(e) else type(e).__name__}: "
              "check the overrides (key=value; see python -m pipeline --hydra-help)")
    if not todo:
        _fail("the sweep has no jobs: a sweep override gives no values (e.g. range(0,0)); give it at "
              "least one value")
    checked = []
    for num, job in enumerate(todo):
        try:
            _config.check_boolean_overrides(job)
            cfg = _config.compose(job)
            with _hydra_config(job, cfg, num if multirun else None):
                _config.check(cfg)
                _check_run_dirs(overrides, cfg)
        except _config.ConfigError as e:
            _fail(str(e))
        except (ValueError, AssertionError, AttributeError, TypeError) as e:  # Hydra's own, on odd overrides
            _fail(f"the command line does not compose: {str(e).splitlines()[0] if str(e) else type(e).__name__}: "
                  "check the overrides (key=value; see python -m pipeline --hydra-help)")
        checked.append((job, num if multirun else None, cfg))
    if multirun:
        try:
            _check_sweep_subdir(overrides, [cfg for *_, cfg in checked])
        except _config.ConfigError as e:
            _fail(str(e))
    return checked


@contextlib.contextmanager
def _hydra_config(job: list[str], cfg, num: int | None):
    """Hydra's config of the job, for the checks to resolve ${hydra:...} (name=run${hydra:job.num})
    as the job will: composed with Hydra's keys, hydra.job.num the job's number in a sweep
    (in a single run it is unset, as in Hydra). Only when the config has such an interpolation."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    if "${hydra:" not in str(OmegaConf.to_container(cfg, resolve=False)):
        yield
        return
    full = _config.compose(job, hydra=True)
    if num is not None:
        OmegaConf.update(full, "hydra.job.num", num)
        OmegaConf.update(full, "hydra.job.id", f"{num}")
    before = HydraConfig.instance().cfg
    HydraConfig.instance().set_config(full)
    try:
        yield
    finally:
        HydraConfig.instance().cfg = before


# An interpolation of Hydra's that differs from job to job of a sweep
_PER_JOB = re.compile(r"\$\{\s*hydra[.:]\s*job\.(num|id|override_dirname)\s*\}")


def _check_sweep_subdir(overrides: list[str], cfgs: list) -> None:
    """hydra.sweep.subdir, when given, must be a folder inside hydra.sweep.dir and one of its own
    per job (Hydra writes each job to sweep.dir/subdir: a constant put every job in one folder,
    each replacing the one before, and ../ or an absolute path wrote outside paths.out)."""
    from omegaconf import OmegaConf

    given = [o for o in overrides if o.lstrip("+~").partition("=")[0] == "hydra.sweep.subdir"]
    if not given:
        return
    arg = given[-1]
    parsed = _value(arg)
    value = arg.partition("=")[2] if parsed is None else str(parsed)
    fix = "leave it out (default: ${hydra.job.num}) or give e.g. hydra.sweep.subdir=job_${hydra.job.num}"
    shape = Path(re.sub(r"\$\{[^}]*\}", "x", value))
    if not value.strip() or shape.is_absolute() or ".." in shape.parts:
        raise _config.ConfigError(f"hydra.sweep.subdir must be a relative folder inside hydra.sweep.dir, got "
                                  f"{value!r}: {fix}")
    if _PER_JOB.search(value) or len(cfgs) < 2:
        return
    names = []
    for cfg in cfgs:  # an interpolation of the job's own config (${seed} in a seed sweep) may do
        try:
            probe = OmegaConf.create({**OmegaConf.to_container(cfg, resolve=False), "_subdir": value})
            names.append(str(probe._subdir))
        except Exception:  # noqa: BLE001 - Hydra's own interpolations (${hydra.job.name}, ...): not per job
            names.append(None)
    if None in names or len(set(names)) < len(names):
        raise _config.ConfigError(f"hydra.sweep.subdir must differ from job to job of the sweep, got {value!r} (the "
                                  f"jobs would write one folder, each replacing the one before): {fix}")


def _config_mode(fixed: list[str]) -> str | None:
    """hydra.mode as the configs set it ("MULTIRUN", "RUN" or None); None too when they do not
    compose (the checks of each job say why)."""
    from omegaconf import OmegaConf

    try:
        mode = OmegaConf.select(_config.compose(fixed, hydra=True), "hydra.mode")
    except _config.ConfigError:
        return None
    return None if mode is None else str(mode).removeprefix("RunMode.")


def _sweeper_overrides(fixed: list[str], overrides: list[str]) -> list[str]:
    """The sweep a config file gives (``hydra.sweeper.params``, e.g. +experiment=fig4_noise), as
    overrides: Hydra's basic sweeper adds them to a multirun, the command line winning for the
    same key. As Hydra, the config is composed without the command line's sweeps (a swept
    experiment's own params are not read). Raises ConfigError when it does not compose."""
    from omegaconf import OmegaConf

    cfg = _config.compose(fixed, hydra=True)
    _check_launcher(cfg)
    params = OmegaConf.select(cfg, "hydra.sweeper.params") or {}
    given = _config.override_keys(overrides)
    return [f"{k}={v}" for k, v in params.items() if str(k) not in given]


# The submitit launcher's whole-number settings: (the least value, null allowed, what it counts,
# the value the error suggests)
_LAUNCHER_NUMBERS = {"timeout_min": (1, False, "minutes", 60), "cpus_per_task": (1, True, "CPUs", 1),
                     "gpus_per_node": (0, True, "GPUs", 1), "tasks_per_node": (1, False, "tasks", 1),
                     "mem_gb": (0, True, "GB; 0: all of the node's memory", 8), "nodes": (1, False, "nodes", 1),
                     "array_parallelism": (1, False, "jobs at a time", 256), "cpus_per_gpu": (1, True, "CPUs", 1),
                     "gpus_per_task": (1, True, "GPUs", 1), "signal_delay_s": (0, False, "seconds", 120),
                     "max_num_timeout": (0, False, "resubmissions", 0)}


def _check_launcher(cfg) -> None:
    """The submitit launcher's whole-number settings (hydra.launcher.timeout_min=-1 passed, and the
    sweep ended in submitit's traceback): each one line, as hydra.launcher.n_jobs."""
    from omegaconf import OmegaConf

    launcher = OmegaConf.select(cfg, "hydra.launcher")
    if launcher is None or "submitit" not in str(launcher.get("_target_", "")):
        return
    for name, (low, none, unit, example) in _LAUNCHER_NUMBERS.items():
        if name not in launcher:
            continue
        try:
            value = launcher[name]
        except Exception:  # noqa: BLE001 - an interpolation of Hydra's runtime: left to Hydra
            continue
        if value is None and none:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise _config.ConfigError(f"hydra.launcher.{name} must be {'null or ' if none else ''}a whole number "
                                      f">= {low} ({unit}), got {value!r}: e.g. hydra.launcher.{name}={example}")


def _grid_source(overrides: list[str]) -> str:
    """The override that brought a config file's sweep (+experiment=NAME), or 'the config'."""
    return next((o for o in overrides if o.lstrip("+~").partition("=")[0] == "experiment"), "the config")


def _grid_without_m(fixed: list[str], overrides: list[str]) -> None:
    """A config file's own sweep (hydra.sweeper.params, e.g. +experiment=fig4_noise) runs with -m
    only: without it Hydra runs one job at the swept keys' defaults, so it is refused, as a
    command-line sweep without -m is."""
    try:
        own = _sweeper_overrides(fixed, overrides)
    except _config.ConfigError:
        return  # (the checks of the job say why it does not compose)
    if own:
        keys = ", ".join(o.split("=", 1)[0] for o in own)
        _fail(f"{_grid_source(overrides)} sweeps {keys} (its hydra.sweeper.params, {len(jobs(overrides + own))} "
              f"jobs): add -m to run the sweep, or give {own[0].split('=', 1)[0]}=VALUE for one run")


def _dropped_grids(todo: list[list[str]], swept: list[str], overrides: list[str]) -> None:
    """A sweep over config files (-m '+experiment=fig4_noise,fig3') whose files have sweeps of
    their own: Hydra's sweeper reads hydra.sweeper.params once, from the config without the
    command line's sweeps, so a swept file's own grid would not run (its job takes the swept
    keys' defaults). Refused, naming the file, the keys and the fix. `swept`: the sweep Hydra
    does run (`_sweeper_overrides`)."""
    from omegaconf import OmegaConf

    given = _config.override_keys(overrides)
    hydras = {o.split("=", 1)[0]: o.split("=", 1)[1] for o in swept}
    for job in todo:
        try:
            params = OmegaConf.select(_config.compose(job, hydra=True), "hydra.sweeper.params") or {}
        except _config.ConfigError:
            continue  # (the checks of each job say why it does not compose)
        dropped = [str(k) for k, v in params.items() if str(k) not in given and hydras.get(str(k)) != str(v)]
        if dropped:
            group = next((o for o in job if o in _swept_values(overrides, job)), _grid_source(job))
            _fail(f"{group} has a sweep of its own ({', '.join(dropped)}, hydra.sweeper.params), which Hydra does "
                  f"not run inside a sweep over config files (it reads the grid once, before the sweep): run "
                  f"-m {group} on its own, or sweep {dropped[0]} on the command line")


def _swept_values(overrides: list[str], job: list[str]) -> list[str]:
    """The overrides of `job` that come from a sweep of the command line (key=value of a=1,2)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    swept = {o.get_key_element() for o in OverridesParser.create().parse_overrides(overrides)
             if o.is_sweep_override()}
    return [o for o in job if o.partition("=")[0] in swept]


def _parse_error(overrides: list[str], error: Exception) -> str:
    """One line for an override Hydra's grammar cannot read: which one, and why."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    bad = overrides[0] if overrides else ""
    for arg in overrides:
        try:
            OverridesParser.create().parse_overrides([arg])
        except OverrideParseException:
            bad = arg
            break
    why = next((x.strip() for x in str(error).splitlines() if x.strip()), "cannot be parsed")
    return (f"the override {bad!r} cannot be parsed ({why}): write key=value, quote lists and "
            "strings with special characters (e.g. 'model.sigma2=[0.1,0.2]'); see "
            "https://hydra.cc/docs/advanced/override_grammar/basic/")


def _check_run_dirs(job: list[str], cfg) -> None:
    """hydra.run.dir / hydra.sweep.dir, when given, must be a folder under paths.out (Hydra
    creates them before any of our code runs)."""
    from pathlib import Path

    from omegaconf import OmegaConf

    out = Path(str(cfg.paths.out)).expanduser().resolve()
    for arg in job:
        key, _, value = arg.lstrip("+~").partition("=")
        if key not in ("hydra.run.dir", "hydra.sweep.dir"):
            continue
        parsed = _value(arg)  # as Hydra reads it: "/a b" and '/a b' are /a b
        value = value if parsed is None else str(parsed)
        if not value.strip():
            raise _config.ConfigError(f"{key} must be a folder, got an empty value: leave it out "
                                      f"(default: under paths.out) or give a folder under {out}")
        try:  # ${paths.out}, ${now:...}: resolved as Hydra will; anything else is left to Hydra
            probe = OmegaConf.merge(OmegaConf.create({"paths": OmegaConf.to_container(cfg.paths, resolve=True)}),
                                    {"probe": value})
            folder = Path(str(probe.probe)).expanduser().resolve()
        except Exception:  # noqa: BLE001 - Hydra's own interpolations (${hydra.job.num}, ...)
            continue
        if folder != out and out not in folder.parents:
            raise _config.ConfigError(f"{key} must be under paths.out ({out}), got {value!r}: "
                                      f"leave it out, or give e.g. {key}={out}/outputs/mine")


def _dry_run_job(cfg, total: dict, later: dict, seen: set) -> None:
    """`dry_run`'s counts of one job, added to total, later and seen."""
    from pipeline import config as _config
    from pipeline import graph
    from pipeline.cache import Cache
    from pipeline.experiment import dataset_status, plan_simulated
    from pipeline.paths import Paths

    folder = Paths.from_config(cfg.paths).cache
    cache = Cache(folder)
    for label, one in _config.check(cfg):
        if one.task.source == "dataset":
            st, unknown = dataset_status(one, cache)
            for stage in unknown:
                later[stage] = later.get(stage, 0) + 1
        else:
            st = graph.status(cache, plan_simulated(label, one).targets)
        for kind, nodes in (("cached", st.cached), ("pending", st.pending)):
            for n in nodes:
                if (str(folder), n.key) not in seen:
                    seen.add((str(folder), n.key))
                    total.setdefault(n.stage, {"cached": 0, "pending": 0})[kind] += 1


def dry_run(checked: list[tuple[list[str], int | None, DictConfig]]) -> int:
    """Print, per stage, how many nodes of these jobs are cached and how many would run; a node
    that several jobs (or tasks) share, e.g. the generated data of a noise.level sweep, counts once.

    A task on a user's data is planned in two steps: until its data are loaded (and noised),
    its fit and diagnose keys are unknown, and those stages are listed as "after load"."""

    total: dict[str, dict[str, int]] = {}
    later: dict[str, int] = {}
    seen: set[tuple[str, str]] = set()  # (cache folder, key)
    for job, num, cfg in checked:  # (the jobs of `precheck`)
        with _hydra_config(job, cfg, num):
            _dry_run_job(cfg, total, later, seen)
    print(f"{'stage':<16}{'cached':>8}{'to run':>8}   ({len(checked)} job(s); nothing was run)")
    for stage, row in sorted(total.items()):
        print(f"{stage:<16}{row['cached']:>8}{row['pending']:>8}")
    for stage, n in sorted(later.items()):
        print(f"{stage:<16}{'':>8}{'after load':>12}  ({n} task(s): keyed by the data's dimensions)")
    print(f"{'total':<16}{sum(r['cached'] for r in total.values()):>8}"
          f"{sum(r['pending'] for r in total.values()):>8}")
    return 0


def _record(run_dir: str, cfg: DictConfig, error: BaseException, status: str, started: str,
            bug: bool = False) -> str:
    """error.json and a run-table row for a run that stopped during its stages (best effort: a
    full disk while recording must not hide the error itself). Returns where the record is,
    for the error line."""
    import errno

    from pipeline import records
    from pipeline.paths import Paths

    try:
        records.record_failure(run_dir, Paths.from_config(cfg.paths), cfg, error, status=status, started=started,
                               bug=bug)
    except Exception as e:  # noqa: BLE001 - reported, and the original error goes on
        why = errno.errorcode.get(getattr(e, "errno", None) or 0) or type(e).__name__
        return f"run folder {run_dir}: pipeline.log; the failure could not be recorded ({why})"
    return f"run folder {run_dir}: pipeline.log, error.json"


def _failed_jobs(started: float) -> list[str]:
    """The job folders of the sweep that just ran that failed: an error.json written since
    `started` (each failed job printed its own line and let the others run)."""
    from pipeline.errors import SweepCallback

    folder = SweepCallback.folder
    if folder is None or not folder.is_dir():
        return []
    return sorted(str(f.parent) for f in folder.rglob("error.json") if f.stat().st_mtime >= started)


def _n_jobs() -> int:
    """The number of job folders of the sweep that just ran (not those an earlier sweep into the
    same folder left: `aggregate.stale_jobs`)."""
    from pipeline.aggregate import AggregateError, stale_jobs, sweep_jobs, sweep_plan
    from pipeline.errors import SweepCallback

    if SweepCallback.folder is None:
        return 0
    try:
        jobs = sweep_jobs(SweepCallback.folder)
        return len(jobs) - len(stale_jobs(SweepCallback.folder, sweep_plan(SweepCallback.folder), jobs))
    except AggregateError:
        return 0


def _job_logs() -> str:
    """Where the jobs' output went when it is not this console: a Slurm sweep's .submitit/."""
    from pipeline.errors import SweepCallback

    folder = SweepCallback.folder
    logs = folder / ".submitit" if folder is not None else None
    return f"the jobs' logs: {logs}" if logs is not None and logs.is_dir() else ""


def _error_doc(error_json: Path) -> dict:
    """A job's error.json ({} if it cannot be read): whether it was a bug, its type and message."""
    import json

    try:
        doc = json.loads(error_json.read_text())
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _to_log(message: str, exc: bool = False, level: int = logging.ERROR) -> None:
    """An error line (and with exc, the traceback) in the run folder's pipeline.log only; the
    console gets the one line of `_fail` (or had the warning already)."""
    record = logging.getLogger("pipeline").makeRecord(
        "pipeline", level, __file__, 0, message, None, sys.exc_info() if exc else None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name=_config.CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    import time
    import traceback

    from pipeline.errors import REPORT, one_line_warnings, user_message
    from pipeline.experiment import run_experiment
    from pipeline.summary import format_summary

    one_line_warnings()  # (also in a launcher's job process)
    # pipeline.log that cannot be written (a full disk): the run's one error line says so, and
    # logging's own "--- Logging error ---" traceback would come before it
    logging.raiseExceptions = False

    try:
        _config.check(cfg)
    except _config.ConfigError as e:
        _fail(str(e))
    for line in _config.data_warnings(cfg):  # what the data's reader assumed (sample period, bounds):
        _to_log(line, level=logging.WARNING)  # on the console already, in the run's pipeline.log too
    hc = HydraConfig.get()
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    full = os.environ.get("HYDRA_FULL_ERROR") == "1"
    try:
        results = run_experiment(cfg, run_dir=hc.runtime.output_dir, overrides=list(hc.overrides.task))
    except KeyboardInterrupt as e:
        where = _record(hc.runtime.output_dir, cfg, e, "interrupted", started)
        _to_log("interrupted")
        if full:
            raise
        _stopped(e, where)
    except Exception as e:
        message = user_message(e)
        where = _record(hc.runtime.output_dir, cfg, e, "failed", started, bug=message is None)
        sweep = hc.mode == RunMode.MULTIRUN  # one job of a sweep: the others still run (cli exits 1 or 2)
        if message is None:
            _to_log("bug", exc=True)
            if full:
                raise
            traceback.print_exc()
            print(f"error: {REPORT} ({where})", file=sys.stderr, flush=True)
            if sweep:
                return
            sys.exit(1)
        _to_log(message)
        if full:
            raise
        if sweep:
            print(f"error: {message} ({where})", file=sys.stderr, flush=True)
            return
        _fail(f"{message} ({where})")
    for entry in results.summary:
        print("\n".join(format_summary(entry)))
        for warning in entry.get("warnings") or []:
            print(f"  warning: {warning}")
    print(f"summary: {results.summary_path}", flush=True)


class Terminated(KeyboardInterrupt):
    """SIGTERM (a scheduler's time limit, `kill`): ends the run as Ctrl-C does, recorded as interrupted."""


def _stopped(e: KeyboardInterrupt, where: str | None = None) -> NoReturn:
    """The one line and the exit status (128 + the signal) of a run stopped by Ctrl-C or SIGTERM;
    where: the run folder's record, when the stop came inside a job."""
    term = isinstance(e, Terminated)
    what = ("terminated (SIGTERM)" if term else "interrupted") + (f" ({where})" if where else "")
    print(f"{what}: the cache keeps every finished stage; run the same command again to go on", file=sys.stderr)
    sys.exit(128 + (signal.SIGTERM if term else signal.SIGINT))


def _terminate(signum, frame) -> None:
    raise Terminated()


def cli() -> None:
    """The console script `lwlspi-pipeline` (= python -m pipeline)."""
    from pipeline.errors import one_line_warnings

    one_line_warnings()
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # (a launcher's own handler is kept)
        signal.signal(signal.SIGTERM, _terminate)
    try:
        _cli()
    except KeyboardInterrupt as e:  # outside a job (the precheck, a launcher waiting for its
        if os.environ.get("HYDRA_FULL_ERROR") == "1":  # jobs): no run folder
            raise
        _stopped(e)
    except Exception as e:  # submitit's UncompletedJobError: a job that ended without a result
        if type(e).__name__ != "UncompletedJobError" or os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        text = str(e).strip()
        if "state: INTERRUPTED" in text or "state: CANCELLED" in text:
            _stopped(KeyboardInterrupt())  # Ctrl-C (or scancel) reached the jobs first
        _fail(f"a job of the sweep ended without a result ({text.splitlines()[0] if text else type(e).__name__}); "
              "the finished stages are cached, so the same command again goes on; fix: for a time or "
              "memory limit raise hydra.launcher.timeout_min or mem_gb (the job's log is named above)")


def _cli() -> None:
    import json

    from pipeline.records import ARGV_ENV

    before = os.environ.get(ARGV_ENV)
    os.environ[ARGV_ENV] = json.dumps(sys.argv)  # what the user typed, for provenance.json (before the rewrite)
    try:
        _run_cli()
    finally:  # a run from Python later in this process records its own sys.argv
        if before is None:
            os.environ.pop(ARGV_ENV, None)
        else:
            os.environ[ARGV_ENV] = before


def _run_cli() -> None:
    try:
        args = parse_command_line(sys.argv[1:])
    except _Refused as e:
        _fail(f"{e}: python -m pipeline --help lists the flags")
    sys.argv[1:] = hydra_argv(args)  # (Hydra's parser takes the flags only before the overrides)
    _config.SOURCE = config_source(args)
    hydra_only = [f"--{f.replace('_', '-')}" for f in HYDRA_ONLY if getattr(args, f)]
    commands = [f for f, on in (("--run", args.run), ("--multirun", args.multirun), ("--cfg", args.cfg),
                                ("--info", args.info), ("--shell-completion", args.shell_completion)) if on]
    if len(commands) > 1:
        _fail(f"only one of --run, --multirun, --cfg, --info and --shell-completion can be given, got "
              f"{' '.join(commands)}")
    if args.resolve and not (args.cfg or args.help):
        _fail("--resolve goes with --cfg or --help (it resolves the config they print): add one, or drop it")
    if hydra_only:  # Hydra's own commands (they print, or re-run a pickled job)
        if args.dry_run:
            _fail(f"--dry-run cannot be combined with {hydra_only[0]}, which runs no stage either: "
                  "give one of them")
        main()
        return
    checked = precheck(args.overrides, multirun=args.multirun)
    if args.dry_run:
        sys.exit(dry_run(checked))
    started = time.time() - 1
    from pipeline.errors import SweepCallback

    SweepCallback.folder = None  # (also for hydra.mode=MULTIRUN, a sweep without -m)
    sys.argv.append("+hydra.callbacks.lwlspi_sweep._target_=pipeline.errors.SweepCallback")
    main()
    failed = _failed_jobs(started)
    if failed:
        from pipeline.errors import TIMEOUT_FIX, slurm_timeout

        docs = [_error_doc(Path(f) / "error.json") for f in failed]
        bugs = [d for d in docs if d.get("bug")]
        logs = _job_logs()
        others = "the other jobs finished" if len(failed) < _n_jobs() else "no job finished"
        message = (f"{len(failed)} job(s) of the sweep failed ({logs or 'lines above'}; error.json in "
                   f"{', '.join(failed)}); {others}")
        if any(slurm_timeout(str(d.get("type")), str(d.get("message"))) for d in docs):
            message += f"; a time limit was reached: {TIMEOUT_FIX}"
        if bugs:  # a bug exits 1, as in a single run
            print(f"error: {message}; {len(bugs)} of them hit a bug (tracebacks "
                  f"{'in the logs' if logs else 'above'})", file=sys.stderr)
            sys.exit(1)
        _fail(message)


if __name__ == "__main__":
    cli()
