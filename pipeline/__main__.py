"""``python -m pipeline``: the Hydra entry point, a thin wrapper around `run_experiment`.

    python -m pipeline                                  # the pendulum, paper settings, 20 trials
    python -m pipeline task=door_push trials=5
    python -m pipeline -m noise.level=0,0.05,0.1 launcher=joblib
    python -m pipeline task=from_dataset data.path=FILE.parquet model.sigma2=0.125 model.w_min=0.03 model.gamma=0.85

See docs/pipeline.md.
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from pipeline import config as _config
from pipeline.paths import CONF_DIR


def _fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def _precheck(argv: list[str]) -> None:
    """Validate every job of the command line before Hydra creates any folder or starts a job.

    Unknown task/experiment names (which Hydra would reject with a long message) and invalid
    values (`pipeline.config.validate`) stop here with one line and exit status 2. Command
    lines with Hydra's own flags (--cfg, --help, -cn, ...) are left to Hydra.
    """
    if any(a.startswith("-") and a not in ("-m", "--multirun") for a in argv):
        return
    overrides = [a for a in argv if not a.startswith("-")]
    groups = {"task": _config.task_names(), "experiment": _config.experiment_names()}
    for arg in overrides:
        key, eq, value = arg.lstrip("+~").partition("=")
        if eq and key in groups:
            for v in value.split(","):
                if v not in groups[key]:
                    _fail(f"{key} must be one of {', '.join(groups[key])}, got {v!r}")
    try:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        parsed = OverridesParser.create().parse_overrides(
            [a for a in overrides if not a.lstrip("+~").startswith("hydra")])
        jobs = [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]
        cfgs = [_config.compose(job) for job in jobs]
    except Exception:  # noqa: BLE001 - Hydra itself reports a malformed command line
        return
    for cfg in cfgs:
        try:
            _config.check(cfg)
        except _config.ConfigError as e:
            _fail(str(e))


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name=_config.CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    from pipeline.stages import format_summary, run_experiment

    try:
        _config.check(cfg)
    except _config.ConfigError as e:
        _fail(str(e))
    hc = HydraConfig.get()
    results = run_experiment(cfg, run_dir=hc.runtime.output_dir, overrides=list(hc.overrides.task))
    for entry in results.summary:
        print("\n".join(format_summary(entry)))
    print(f"summary: {results.summary_path}", flush=True)


if __name__ == "__main__":
    _precheck(sys.argv[1:])
    main()
