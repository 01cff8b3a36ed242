"""The budgets of the report commands (conf/reproduce/*.yaml, or a path): loaded and checked at once.

Each command reads its own kind of budget: ``reproduce`` those of conf/reproduce/paper.yaml,
``beyond`` those of beyond.yaml, ``peers`` those of peers.yaml. `load_budget` refuses, before
anything is planned or run, a budget of another kind, a key that the command does not read (a
misspelt one), a duplicated run or variant name, a `base` that names no run, and values the
command cannot use; every refusal is one ``ConfigError`` line naming the file and the fix.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from pipeline import config as _config
from pipeline.paths import CONF_DIR

__all__ = ["DEFAULTS", "budget_file", "budget_names", "load_budget"]

DEFAULTS = {"reproduce": "paper", "beyond": "beyond", "peers": "peers"}  # command -> its default budget
REQUIRED = {"reproduce": ("trials", "overrides", "runs", "sensitivity"),  # the keys each command reads
            "beyond": ("trials", "pendulum", "doors", "global_lspi", "global_data", "gym", "limits", "targets"),
            "peers": ("paper", "gym", "gym_lwlspi", "fqi", "peers")}
FREE = {"grids", "limits", "fqi.n_actions_per_dim"}  # mappings whose keys are names, not settings
KINDS = ("pendulum", "doors")


class BudgetError(_config.ConfigError):
    """A budget file the command cannot run."""


def budget_file(budget: str) -> str:
    """How a budget is named in messages and reports: conf/reproduce/<name>.yaml, or the path given."""
    return budget if _is_path(budget) else f"conf/reproduce/{budget}.yaml"


def _is_path(budget: str) -> bool:
    return "/" in budget or budget.endswith((".yaml", ".yml"))


def _raw(budget: str) -> DictConfig:
    """The budget with its `defaults` merged under it (reproduce.load_spec, with the path message)."""
    from pipeline.report.reproduce import load_spec

    path = Path(budget).expanduser() if _is_path(budget) else CONF_DIR / "reproduce" / f"{budget}.yaml"
    if not path.is_file():
        raise BudgetError(f"no budget file {budget_file(budget)}")
    try:
        spec = load_spec(str(path.resolve()) if _is_path(budget) else budget)
    except _config.ConfigError:
        raise
    except Exception as e:  # a YAML error, or `defaults` naming no file
        raise BudgetError(f"{budget_file(budget)} cannot be read: {str(e).splitlines()[0]}") from None
    spec.budget = budget
    return spec


def _kind_of(spec: DictConfig) -> str | None:
    """The command whose required keys are all in `spec` (None: none)."""
    for command in ("beyond", "peers", "reproduce"):
        if set(REQUIRED[command]) <= set(spec.keys()):
            return command
    return None


_DEFAULT_CACHE: dict[str, dict] = {}


def _default(name: str) -> dict:
    if name not in _DEFAULT_CACHE:
        spec = OmegaConf.load(CONF_DIR / "reproduce" / f"{name}.yaml")
        _DEFAULT_CACHE[name] = OmegaConf.to_container(spec)
    return _DEFAULT_CACHE[name]


def budget_names(command: str) -> list[str]:
    """The files of conf/reproduce/ that are budgets of `command`."""
    names = []
    for p in sorted((CONF_DIR / "reproduce").glob("*.yaml")):
        try:
            if _kind_of(_raw(p.stem)) == command:
                names.append(p.stem)
        except _config.ConfigError:
            continue
    return names


def _int(spec, key: str, file: str, low: int = 1) -> None:
    v = OmegaConf.select(spec, key)
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise BudgetError(f"{file}: {key} must be an integer >= {low}, got {v!r}")


def _unique(names: list[str], what: str, file: str) -> None:
    seen = set()
    for n in names:
        if n in seen:
            raise BudgetError(f"{file}: the {what} name {n!r} is given twice (the second would overwrite the "
                              "first); give each a name of its own")
        seen.add(n)


def _subset(values, allowed, key: str, file: str) -> None:
    for v in values or []:
        if v not in allowed:
            raise BudgetError(f"{file}: {key} must be among {', '.join(map(str, allowed))}, got {v!r}")


def _check_reproduce(spec: DictConfig, file: str) -> None:
    from pipeline.report.stages import COST_READINGS
    from sims.pendulum import T_UP_ANGLES, TEST_STARTS

    _int(spec, "trials", file)
    runs = list(spec.runs or [])
    for r in [*runs, *(spec.sensitivity or [])]:
        if r.get("kind") not in KINDS:
            raise BudgetError(f"{file}: kind must be one of {', '.join(KINDS)}, got {r.get('kind')!r} "
                              f"(in {OmegaConf.to_container(r)})")
        exp = r.get("experiment")
        if not (CONF_DIR / "experiment" / f"{exp}.yaml").is_file():
            raise BudgetError(f"{file}: no experiment file conf/experiment/{exp}.yaml (in {OmegaConf.to_container(r)})")
    names = [str(r.name) for r in runs] + [str(s.experiment) for s in spec.sensitivity or []]
    _unique(names, "run", file)
    plain = {str(r.name): str(r.kind) for r in runs if r.get("sweep") is None}
    for name, kind in (("fig3", "pendulum"), ("table1", "doors")):
        if plain.get(name) != kind:
            raise BudgetError(f"{file}: the report needs a {kind} run named {name!r} without a sweep (runs)")
    for s in spec.sensitivity or []:
        if str(s.base) not in plain:
            raise BudgetError(f"{file}: sensitivity {s.experiment}: base {s.base!r} names no run; give one of "
                              f"{', '.join(plain)}")
    swept = {str(r.experiment) for r in runs if r.get("sweep") is not None}
    for exp, points in (spec.get("grids") or {}).items():
        if not points:
            raise BudgetError(f"{file}: grids.{exp} is empty: a sweep needs at least one point (or leave "
                              f"{exp} out of grids to sweep the experiment file's own grid)")
        if exp not in swept:
            raise BudgetError(f"{file}: grids.{exp}: no swept run has experiment {exp!r}; give one of "
                              f"{', '.join(sorted(swept))}")
    rd = spec.get("readings")
    if rd is not None:
        if plain.get(str(rd.run)) != "pendulum":
            raise BudgetError(f"{file}: readings.run {rd.run!r} names no pendulum run; give one of "
                              f"{', '.join(n for n, k in plain.items() if k == 'pendulum')}")
        _subset(rd.cost, COST_READINGS, "readings.cost", file)
        _subset(rd.starts, TEST_STARTS, "readings.starts", file)
        _subset(rd.t_up_angle, T_UP_ANGLES, "readings.t_up_angle", file)
        _subset(rd.action_term, (True, False), "readings.action_term", file)
        for h in rd.horizons or []:
            if isinstance(h, bool) or not isinstance(h, int | float) or h <= 0:
                raise BudgetError(f"{file}: readings.horizons must be positive seconds, got {h!r}")


def _check_beyond(spec: DictConfig, file: str) -> None:
    _int(spec, "trials", file)
    for key in ("global_data.n_episodes", "global_data.n_steps", "gym.n_episodes", "gym.trials", "gym.test_episodes"):
        _int(spec, key, file)
    for kind in KINDS:
        names = [str(v.name) for v in spec[kind] or []]
        _unique(names, f"{kind} variant", file)
        for v in spec[kind] or []:
            base = v.get("base", "literal" if kind == "pendulum" else "")
            if base not in ("", None) and str(base) not in names:
                raise BudgetError(f"{file}: {kind} variant {v.name}: base {base!r} names no {kind} variant; "
                                  f"give one of {', '.join(names)} (or '' for none)")
    if "literal" not in [str(v.name) for v in spec.pendulum or []]:
        raise BudgetError(f"{file}: the report needs a pendulum variant named 'literal' (the rows' base)")
    _unique([str(v.name) for v in spec.gym.variants or []], "gym variant", file)
    if not spec.gym.variants:
        raise BudgetError(f"{file}: gym.variants is empty; give at least one")
    _unique([str(v.name) for v in spec.limits or []], "limit", file)
    for v in spec.limits or []:
        _check_limit(v, file)


def _check_limit(limit: DictConfig, file: str) -> None:
    """A limit of a budget, as baselines.dp.check_limit refuses its arguments (told before any stage
    runs, not by its stage after the others)."""
    import inspect

    from baselines.dp import check_limit

    args = OmegaConf.to_container(limit)
    name, task = args.pop("name", None), args.pop("task", None)
    known = [p for p in inspect.signature(check_limit).parameters if p != "system_name"]
    unknown = sorted(set(args) - set(known))
    if unknown:
        raise BudgetError(f"{file}: limit {name}: unknown setting {unknown[0]!r}; give some of "
                          f"{', '.join(known)}, beside name and task")
    try:
        check_limit(str(task), **args)
    except ValueError as e:
        raise BudgetError(f"{file}: limit {name}: {e}") from None


def _check_peers(spec: DictConfig, file: str) -> None:
    _unique([str(v.name) for v in spec.paper or []], "paper task", file)
    _unique([str(v.env) for v in spec.gym or []], "gym env", file)
    for i, v in enumerate(spec.gym or []):
        _check_gym_env(str(v.env), f"{file}: gym[{i}].env")


def _check_gym_env(env_id: str, where: str) -> None:
    """A Gymnasium task of a budget: an id gymnasium knows, with a Box action space (the adapter's
    and the learners' need), told before anything is planned. An environment whose simulator is
    not installed here (MuJoCo) is left to its stage, which says so."""
    import gymnasium
    from gymnasium.error import DependencyNotInstalled, Error

    try:
        env = gymnasium.make(env_id)
    except DependencyNotInstalled:
        return
    except Error as e:
        raise BudgetError(f"{where} = {env_id!r}: {e}; fix: give the id of a registered environment "
                          "(gymnasium.pprint_registry() lists them)") from None
    try:
        space = env.action_space
    finally:
        env.close()
    if not isinstance(space, gymnasium.spaces.Box):
        raise BudgetError(f"{where} = {env_id!r} has a {space} action space; the adapter and the learners need "
                          "continuous commands (a Box action space): give a task with one")


def load_budget(budget: str | None, command: str) -> DictConfig:
    """The budget `budget` (a name of conf/reproduce/, or a path) of `command`, checked (see the module)."""
    budget = budget or DEFAULTS[command]
    file = budget_file(budget)
    try:
        spec = _raw(budget)
    except BudgetError as e:
        if str(e).startswith("no budget file"):
            raise BudgetError(f"{e}; give one of {', '.join(budget_names(command))} or the path of a budget "
                              f"file (see docs/reports.md)") from None
        raise
    kind = _kind_of(spec)
    if kind != command:
        what = f"a {kind} budget" if kind else "not a budget of any report command"
        missing = [k for k in REQUIRED[command] if k not in spec]
        raise BudgetError(f"{file} is {what}, not one of {command} (it has no {', '.join(missing)}); give one of "
                          f"{', '.join(budget_names(command))} or a path")
    container = OmegaConf.to_container(spec)
    container.pop("budget", None)
    found = _config.unknown_key(container, _default(DEFAULTS[command]), free=FREE)  # keys as the default's
    if found:
        key, known = found
        where = key.rpartition(".")[0]
        raise BudgetError(f"{file}: unknown key {key!r} (the known keys{' of ' + where if where else ''}: "
                          f"{', '.join(known)}); fix the spelling or remove it")
    {"reproduce": _check_reproduce, "beyond": _check_beyond, "peers": _check_peers}[command](spec, file)
    return spec


