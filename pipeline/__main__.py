"""``python -m pipeline``: the Hydra entry point, a thin wrapper around `run_experiment`.

    python -m pipeline                                  # the pendulum, paper settings, 20 trials
    python -m pipeline task=door_push trials=5
    python -m pipeline -m noise.level=0,0.05,0.1 launcher=joblib
    python -m pipeline task=from_dataset data.path=FILE.parquet model.sigma2=0.125 model.w_min=0.03 model.gamma=0.85
    python -m pipeline +experiment=table1 --dry-run     # the stages that would run, and those cached

See docs/pipeline.md.
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

import itertools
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


def _fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def jobs(overrides: list[str]) -> list[list[str]]:
    """The jobs of a command line: the cartesian product of its sweep overrides (a=1,2 b=x,y),
    each as a list of plain overrides, as Hydra's basic sweeper forms them. Hydra's own keys
    (hydra.*) are left out: they do not change what is computed."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    mine = [a for a in overrides if not a.lstrip("+~").startswith("hydra")]
    parsed = OverridesParser.create().parse_overrides(mine)
    choices = []
    for text, o in zip(mine, parsed, strict=True):
        if o.is_sweep_override():
            prefix = text[: len(text) - len(text.lstrip("+~"))]
            choices.append([f"{prefix}{o.key_or_group}={v}" for v in o.sweep_string_iterator()])
        else:
            choices.append([text])
    return [list(job) for job in itertools.product(*choices)]


def precheck(argv: list[str]) -> list:
    """Validate every job of the command line before Hydra creates any folder or starts a job.

    Unknown task/experiment names, values that do not compose (a misspelt switch, a wrong
    type), and invalid values (`pipeline.config.check`) stop here with one line and exit
    status 2. Returns the composed configs. Command lines with Hydra's own flags (--cfg,
    --help, -sc, ...) are left to Hydra, and so is a malformed override (Hydra names it).
    """
    from hydra.errors import OverrideParseException

    overrides = [a for a in argv if not a.startswith("-")]
    groups = {"task": _config.task_names(), "experiment": _config.experiment_names()}
    for arg in overrides:
        key, eq, value = arg.lstrip("+~").partition("=")
        try:
            arg.encode("utf-8")
        except UnicodeEncodeError:
            _fail(f"{key}: the value holds bytes that are not UTF-8 (a file name in another encoding?), "
                  "which Hydra cannot read: rename the file, or give a link to it with a UTF-8 name")
        if eq and key in groups:
            for v in value.split(","):
                if v not in groups[key]:
                    _fail(f"{key} must be one of {', '.join(groups[key])}, got {v!r}")
        if eq and key == "hydra.launcher.n_jobs" and not re.fullmatch(r"-?[1-9][0-9]*", value.strip()):
            _fail(f"hydra.launcher.n_jobs must be a whole number of parallel jobs, >= 1 (or -1: one per "
                  f"core), got {value!r}")
    try:
        if any(a in ("-m", "--multirun") for a in argv):  # an experiment's own sweep, as Hydra runs it
            overrides = overrides + _sweeper_overrides(overrides)
        todo = jobs(overrides)
    except OverrideParseException as e:
        _fail(_parse_error(overrides, e))
    if not todo:
        _fail("the sweep has no jobs: a sweep override gives no values (e.g. range(0,0)); give it at "
              "least one value")
    cfgs = []
    for job in todo:
        try:
            cfg = _config.compose(job)
            _config.check(cfg)
            _check_run_dirs(overrides, cfg)
        except _config.ConfigError as e:
            _fail(str(e))
        cfgs.append(cfg)
    return cfgs


def _sweeper_overrides(overrides: list[str]) -> list[str]:
    """The sweep a config file gives (``hydra.sweeper.params``, e.g. +experiment=fig4_noise), as
    overrides: Hydra's basic sweeper adds them to a multirun, the command line winning for the
    same key. [] when the config does not compose (its error is said by the checks after)."""
    from omegaconf import OmegaConf

    first = next(iter(jobs(overrides)), [])  # (no job at all: said by the precheck after)
    try:
        cfg = _config.compose(first, hydra=True)
    except _config.ConfigError:  # reported by the checks of each job
        return []
    params = OmegaConf.select(cfg, "hydra.sweeper.params") or {}
    given = _config.override_keys(overrides)
    return [f"{k}={v}" for k, v in params.items() if str(k) not in given]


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


def dry_run(cfgs: list) -> int:
    """Print, per stage, how many nodes of these jobs are cached and how many would run.

    A task on a user's data is planned in two steps: until its data are loaded (and noised),
    its fit and diagnose keys are unknown, and those stages are listed as "after load"."""
    from pipeline import config as _config
    from pipeline import graph
    from pipeline.cache import Cache
    from pipeline.experiment import dataset_status, plan_simulated
    from pipeline.paths import Paths

    total: dict[str, dict[str, int]] = {}
    later: dict[str, int] = {}
    for cfg in cfgs:
        cache = Cache(Paths.from_config(cfg.paths).cache)
        for label, one in _config.check(cfg):
            if one.task.source == "dataset":
                st, unknown = dataset_status(one, cache)
                for stage in unknown:
                    later[stage] = later.get(stage, 0) + 1
            else:
                st = graph.status(cache, plan_simulated(label, one).targets)
            for stage, row in st.table().items():
                t = total.setdefault(stage, {"cached": 0, "pending": 0})
                t["cached"] += row["cached"]
                t["pending"] += row["pending"]
    print(f"{'stage':<16}{'cached':>8}{'to run':>8}   ({len(cfgs)} job(s); nothing was run)")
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


def _is_bug(error_json: Path) -> bool:
    """Whether a job's error.json records a bug (an unexpected exception, not a user error)."""
    import json

    try:
        return bool(json.loads(error_json.read_text()).get("bug"))
    except (OSError, ValueError, AttributeError):
        return False


def _to_log(message: str, exc: bool = False) -> None:
    """An error line (and with exc, the traceback) in the run folder's pipeline.log only; the
    console gets the one line of `_fail`."""
    import logging

    record = logging.getLogger("pipeline").makeRecord(
        "pipeline", logging.ERROR, __file__, 0, message, None, sys.exc_info() if exc else None)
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

    try:
        _config.check(cfg)
    except _config.ConfigError as e:
        _fail(str(e))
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
    argv = sys.argv[1:]
    multirun = [a for a in argv if a in ("-m", "--multirun")]
    if multirun:  # Hydra's parser takes it only before the overrides: put it there
        argv = multirun[:1] + [a for a in argv if a not in ("-m", "--multirun")]
        sys.argv[1:] = argv
    own_flags = any(a.startswith("-") and a not in ("-m", "--multirun", DRY_RUN) for a in argv)
    cfgs = [] if own_flags else precheck([a for a in argv if a != DRY_RUN])
    if DRY_RUN in argv:
        sys.exit(dry_run(cfgs))
    started = time.time() - 1
    if not own_flags:  # (also for hydra.mode=MULTIRUN, a sweep without -m)
        from pipeline.errors import SweepCallback

        SweepCallback.folder = None
        sys.argv.append("+hydra.callbacks.lwlspi_sweep._target_=pipeline.errors.SweepCallback")
    main()
    failed = _failed_jobs(started)
    if failed:
        bugs = [f for f in failed if _is_bug(Path(f) / "error.json")]
        message = (f"{len(failed)} job(s) of the sweep failed (lines above; error.json in "
                   f"{', '.join(failed)}); the other jobs finished")
        if bugs:  # a bug exits 1, as in a single run
            print(f"error: {message}; {len(bugs)} of them hit a bug (tracebacks above)", file=sys.stderr)
            sys.exit(1)
        _fail(message)


if __name__ == "__main__":
    cli()
