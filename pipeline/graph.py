"""The stage graph: what a stage is, what its key is, and the one runner that computes them.

Everything that produces a number goes through here: the trials of ``python -m pipeline``,
the paper's figures, the runs beyond the paper, the baselines and the DP limits.

A *stage* is a plain function registered with `stage`::

    @stage("fit", version=1, sources=("lwlspi", "pipeline.data.dataset"))
    def fit(params: dict, inputs: dict[str, Entry], out: Path) -> list[str]:
        ...  # read inputs["data"].file("dataset.parquet"), write files into out, name them

A *node* is one call of a stage: the stage's name, its parameters (plain JSON) and its input
nodes. Its key is the sha256 of {stage, code version, params, input keys}; the code version is
the stage's own `version`, the package version and the digest of the `sources` it runs. So the
key of every node of a graph is known before anything runs, and nothing but its declared
inputs, parameters and code can change a node's output (`pipeline.cache` keeps it whole).

The runner (`run`) takes the nodes a caller wants, finds those not in the cache, and computes
them in *waves*: a wave holds every pending node whose pending inputs lie in earlier waves,
except that a node with one pending input joins its input's wave (a chain such as generate ->
noise -> fit -> evaluate is one unit of work). Each wave's chains are dealt into parts, and the
parts run either in this process or as the jobs of one Hydra multirun of `pipeline.worker` on
any launcher (basic, joblib, submitit_local, submitit_slurm): the same function computes a
part in both cases, and a node's bytes do not depend on who computed it. Two parts that need
the same node wait on its cache lock, and the second finds it done.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pipeline.cache import Cache, Entry, code_version, digest
from pipeline.io import write_json

log = logging.getLogger("pipeline")


# =============================================================================================
# Stages
# =============================================================================================


@dataclass(frozen=True)
class Stage:
    """A registered stage: its function, its code version and the sources hashed into its key."""

    name: str
    fn: Callable[[dict, dict[str, Entry], Path], Iterable[str] | None]
    version: int
    sources: tuple[str, ...]
    local: bool = False  # cheap (it gathers others' outputs): runs where the graph is run
    # several nodes at once (``batched``): batch_key(params) -> a key (nodes of one key are
    # computed together) or None (this node alone); batch(params_list, inputs_list) -> one
    # compute(out) per node, writing the bytes ``fn`` writes
    batch_key: Callable[[dict], str | None] | None = None
    batch: Callable[[list[dict], list[dict[str, Entry]]], list[Callable[[Path], Iterable[str]]]] | None = None

    def code(self) -> dict:
        return code_version(self.version, self.sources)


STAGES: dict[str, Stage] = {}


def stage(name: str, *, version: int, sources: Sequence[str], local: bool = False):
    """Register ``fn(params, inputs, out) -> file names`` as the stage `name`.

    version : bump when the function's own code changes what it writes.
    sources : the packages or modules whose source digest is part of the key (an edit of
        the algorithm or of a simulator invalidates what they produced).
    local : a cheap stage that only gathers other stages' outputs (a table of trials): it is
        computed in the process that runs the graph, never sent to a launcher.
    """
    def register(fn):
        if name in STAGES and STAGES[name].fn.__qualname__ != fn.__qualname__:
            raise ValueError(f"stage {name!r} is registered twice")
        STAGES[name] = Stage(name, fn, int(version), tuple(sources), bool(local))
        return fn
    return register


def batched(name: str, key: Callable[[dict], str | None]):
    """Register ``batch(params_list, inputs_list) -> [compute(out), ...]`` for the stage `name`:
    its missing nodes of one ``key(params)`` are computed together (``ensure_all``), each still
    an entry of its own, with the bytes the stage's function writes (the key and the cache do
    not change; the batch is only faster)."""
    def register(fn):
        STAGES[name] = replace(STAGES[name], batch_key=key, batch=fn)
        return fn
    return register


def _load_stage_modules() -> None:
    """Import the modules that register stages (a worker process starts with none)."""
    import importlib

    for module in STAGE_MODULES:
        importlib.import_module(module)


# Every module that defines stages; a worker imports them all before computing a part.
STAGE_MODULES = ("pipeline.stages", "pipeline.report.baseline_stages", "pipeline.report.stages",
                 "pipeline.report.peer_stages")


# =============================================================================================
# Nodes
# =============================================================================================


def _plain_json(value: Any) -> Any:
    """`value` as the JSON round trip gives it (tuples -> lists, numpy -> lists), so a stage
    gets the same params whether it runs here or in a worker that read them from a file."""
    return json.loads(json.dumps(value, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v)))


@dataclass(frozen=True, eq=False)
class Node:
    """One call of a stage. Build with `node`; `key` identifies its output in the cache.

    context : values the stage needs but that cannot change its output, kept out of the key
        (e.g. the path of a user's file whose sha256 is in params).
    """

    stage: str
    params: dict
    inputs: dict[str, Node]
    key: str
    context: dict = field(default_factory=dict)

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other) -> bool:
        return isinstance(other, Node) and other.key == self.key

    def __repr__(self) -> str:
        return f"Node({self.stage}:{self.key[:12]})"


def node(stage_name: str, params: Mapping[str, Any], inputs: Mapping[str, Node] | None = None,
         context: Mapping[str, Any] | None = None) -> Node:
    """The node of `stage_name` on `params` and `inputs` (its key computed now)."""
    _load_stage_modules()
    if stage_name not in STAGES:
        raise KeyError(f"no stage named {stage_name!r}; known: {', '.join(sorted(STAGES))}")
    params = _plain_json(dict(params))
    inputs = dict(inputs or {})
    key = digest({"stage": stage_name, "code": STAGES[stage_name].code(), "params": params,
                  "inputs": {name: n.key for name, n in sorted(inputs.items())}})
    return Node(stage_name, params, inputs, key, _plain_json(dict(context or {})))


def closure(targets: Iterable[Node], known: Iterable[str] = ()) -> list[Node]:
    """Every node the targets need, inputs before the nodes that read them (each once); the
    nodes whose keys are `known`, and what only they need, are left out."""
    order: list[Node] = []
    seen: set[str] = set(known)

    def visit(n: Node) -> None:
        stack = [(n, iter(sorted(n.inputs.items())))]
        seen.add(n.key)
        while stack:
            top, it = stack[-1]
            for _, child in it:
                if child.key not in seen:
                    seen.add(child.key)
                    stack.append((child, iter(sorted(child.inputs.items()))))
                    break
            else:
                stack.pop()
                order.append(top)

    for t in targets:
        if t.key not in seen:
            visit(t)
    return order


# =============================================================================================
# Computing one node, and one part of a wave (the same code in this process and in workers)
# =============================================================================================


class Counter:
    """Nodes computed and found, per stage."""

    def __init__(self) -> None:
        self.by_stage: dict[str, dict[str, int]] = {}
        self.computed_keys: set[str] = set()

    def add(self, n: Node, computed: bool) -> None:
        c = self.by_stage.setdefault(n.stage, {"computed": 0, "cached": 0})
        c["computed" if computed else "cached"] += 1
        if computed:
            self.computed_keys.add(n.key)

    @property
    def computed(self) -> int:
        return sum(c["computed"] for c in self.by_stage.values())

    @property
    def cached(self) -> int:
        return sum(c["cached"] for c in self.by_stage.values())


def ensure(cache: Cache, n: Node, done: dict[str, Entry], counter: Counter | None = None) -> Entry:
    """The trusted entry of `n`, computing it (and any missing input, inputs first) if needed.

    done : entries already known in this process (key -> Entry), filled as nodes complete.
    Only one cache lock is held at a time, so two processes can never wait on each other.
    """
    for m in closure([n], known=done):  # (what only a known node reads is not needed)
        st = STAGES[m.stage]
        inputs = {name: done[child.key] for name, child in m.inputs.items()}

        def compute(out: Path, st=st, m=m, inputs=inputs):
            return st.fn(dict(m.params, **m.context), inputs, out)

        entry = cache.get_or_compute(m.stage, m.key, compute,
                                     meta={"params": m.params,
                                           "inputs": {k: v.key for k, v in m.inputs.items()}})
        done[m.key] = entry
        if counter is not None:
            counter.add(m, entry.computed)
    return done[n.key]


# At most this many nodes of one batch key are computed together (bounds a batch's memory).
BATCH_SIZE = 64


def _batch_key(n: Node) -> str | None:
    st = STAGES[n.stage]
    return None if st.batch is None else st.batch_key(n.params)


def ensure_all(cache: Cache, targets: Iterable[Node], done: dict[str, Entry], counter: Counter | None = None,
               step: Callable[[str], None] | None = None) -> None:
    """``ensure`` of every target, in closure order, except that the missing nodes of a batched
    stage (``batched``) whose inputs are ready are held back and computed together, by batch key
    in groups of at most BATCH_SIZE; the nodes that read them are computed after. step(stage)
    after each node."""
    held: list[Node] = []
    after: list[Node] = []
    waiting: set[str] = set()
    for m in closure(list(targets), known=done):
        if any(c.key in waiting for c in m.inputs.values()):
            after.append(m)
            waiting.add(m.key)
        elif _batch_key(m) is not None and cache.lookup(m.stage, m.key) is None:
            held.append(m)
            waiting.add(m.key)
        else:
            ensure(cache, m, done, counter)
            if step:
                step(m.stage)
    for block in _blocks(held):
        _compute_batch(cache, block, done, counter)
        for m in block:
            if step:
                step(m.stage)
    for m in after:
        ensure(cache, m, done, counter)
        if step:
            step(m.stage)


def _compute_batch(cache: Cache, block: list[Node], done: dict[str, Entry], counter: Counter | None) -> None:
    """The nodes of one batch key, computed by the stage's batch function, each written as its own
    entry; each entry's profile is charged an equal share of the batch's time."""
    st = STAGES[block[0].stage]
    todo = [m for m in block if cache.lookup(m.stage, m.key) is None]  # another job may have done some
    computes = []
    if todo:
        cpu0, wall0 = time.process_time(), time.perf_counter()
        computes = st.batch([dict(m.params, **m.context) for m in todo],
                            [{name: done[c.key] for name, c in m.inputs.items()} for m in todo])
        share = {"cpu_s": (time.process_time() - cpu0) / len(todo),
                 "wall_s": (time.perf_counter() - wall0) / len(todo)}
    by_key = dict(zip((m.key for m in todo), computes, strict=True))
    for m in block:
        if m.key in by_key:
            entry = cache.get_or_compute(m.stage, m.key, by_key[m.key], spent_before=share,
                                         meta={"params": m.params,
                                               "inputs": {k: v.key for k, v in m.inputs.items()}})
        else:
            entry = ensure(cache, m, done)
        done[m.key] = entry
        if counter is not None:
            counter.add(m, entry.computed)


def _blocks(nodes: Sequence[Node]) -> list[list[Node]]:
    """The nodes in units of work: those of one batch key together (at most BATCH_SIZE, in order
    of first appearance), every other node alone."""
    out: list[list[Node]] = []
    open_blocks: dict[str, list[Node]] = {}
    for n in nodes:
        k = _batch_key(n)
        if k is None:
            out.append([n])
            continue
        if k not in open_blocks or len(open_blocks[k]) >= BATCH_SIZE:
            open_blocks[k] = []
            out.append(open_blocks[k])
        open_blocks[k].append(n)
    return out


# =============================================================================================
# Waves and parts
# =============================================================================================


def waves(pending: Sequence[Node]) -> list[list[Node]]:
    """The pending nodes (in closure order) grouped into waves; chains stay in one wave."""
    index = {n.key: n for n in pending}
    rank: dict[str, int] = {}
    for n in pending:
        deps = [c for c in n.inputs.values() if c.key in index]
        if not deps:
            rank[n.key] = 0
        elif len(deps) == 1 and _batch_key(n) is None:
            rank[n.key] = rank[deps[0].key]
        else:
            rank[n.key] = max(rank[c.key] for c in deps) + 1
    out: list[list[Node]] = [[] for _ in range(max(rank.values(), default=-1) + 1)]
    for n in pending:
        out[rank[n.key]].append(n)
    return out


def chain_ends(wave: Sequence[Node]) -> list[Node]:
    """The nodes of a wave that no other node of the same wave reads (one per chain)."""
    keys = {n.key for n in wave}
    read = {c.key for n in wave for c in n.inputs.values() if c.key in keys}
    return [n for n in wave if n.key not in read]


def deal(ends: Sequence[Node], n_parts: int) -> list[list[Node]]:
    """Deal the chain ends into at most n_parts parts, round robin (in order); the nodes of one
    batch (``_blocks``) go to one part together."""
    blocks = _blocks(ends)
    n_parts = max(1, min(int(n_parts), len(blocks)))
    return [[n for b in blocks[i::n_parts] for n in b] for i in range(n_parts)]


# =============================================================================================
# Plans: a wave written down for worker processes
# =============================================================================================


def plan_document(parts: Sequence[Sequence[Node]], cache_root: Path) -> dict:
    nodes: dict[str, dict] = {}
    for n in closure([t for part in parts for t in part]):
        nodes[n.key] = {"stage": n.stage, "params": n.params, "context": n.context,
                        "inputs": {k: v.key for k, v in n.inputs.items()}}
    return {"cache": str(cache_root), "nodes": nodes,
            "parts": [[t.key for t in part] for part in parts]}


def nodes_from_plan(doc: dict) -> dict[str, Node]:
    built: dict[str, Node] = {}
    specs = doc["nodes"]

    def build(key: str) -> Node:
        if key not in built:
            spec = specs[key]
            built[key] = Node(spec["stage"], spec["params"],
                              {name: build(k) for name, k in spec["inputs"].items()}, key,
                              spec.get("context", {}))
        return built[key]

    for key in specs:
        build(key)
    return built


def run_part(doc: dict, part: int) -> Counter:
    """Compute part `part` of a plan document (what each worker job does)."""
    _load_stage_modules()
    cache = Cache(doc["cache"])
    nodes = nodes_from_plan(doc)
    counter = Counter()
    ensure_all(cache, [nodes[key] for key in doc["parts"][part]], {}, counter)
    return counter


# =============================================================================================
# Launchers
# =============================================================================================


# Parts of a wave per joblib worker: enough for the workers to end together (a part is taken
# when one is done), few enough that Hydra's composition of every job's config (about 0.2
# CPU-seconds twice per job) stays small: 32 parts cost about 7 CPU-seconds a wave, 8 about 2.
PARTS_PER_WORKER = 4


@dataclass(frozen=True)
class Launcher:
    """Where the parts of a wave run.

    name : None = in this process, one part after another; else a launcher of conf/launcher/
        (basic, joblib, submitit_local, submitit_slurm), through one Hydra multirun of
        `python -m pipeline.worker` per wave.
    overrides : further Hydra overrides for that multirun (e.g. hydra.launcher.partition=cpu).
    parts : how many parts a wave is dealt into (default: 1 in this process; with joblib
        PARTS_PER_WORKER per worker process; otherwise 32, a cluster's jobs).
    """

    name: str | None = None
    overrides: tuple[str, ...] = ()
    parts: int | None = None

    @property
    def n_parts(self) -> int:
        if self.parts:
            return self.parts
        if self.name is None:
            return 1
        if self.name == "joblib":
            return PARTS_PER_WORKER * self._joblib_workers()
        return 32

    def _joblib_workers(self) -> int:
        """hydra.launcher.n_jobs of this run: an override, else conf/launcher/joblib.yaml's (-1: every CPU)."""
        from omegaconf import OmegaConf

        from pipeline.paths import CONF_DIR

        n = OmegaConf.load(Path(CONF_DIR) / "launcher" / "joblib.yaml").hydra.launcher.n_jobs
        for o in self.overrides:
            key, _, value = o.lstrip("+~").partition("=")
            if key == "hydra.launcher.n_jobs" and value.lstrip("-").isdigit():
                n = int(value)
        return max(1, os.cpu_count() or 1) if int(n) < 0 else max(1, int(n))

    def run(self, doc: dict, workdir: Path) -> None:
        if self.name is None:
            for i in range(len(doc["parts"])):
                run_part(doc, i)
            return
        workdir.mkdir(parents=True, exist_ok=True)
        plan_path = write_json(workdir / "plan.json", doc)
        parts = ",".join(str(i) for i in range(len(doc["parts"])))
        cmd = [sys.executable, "-m", "pipeline.worker", "-m", f"plan={plan_path}", f"part={parts}",
               f"launcher={self.name}", f"hydra.sweep.dir={workdir}", *self.overrides]
        log.info(f"wave of {len(doc['parts'])} part(s) on launcher={self.name}: {workdir}")
        # its own process group, so that stopping this run (Ctrl-C, SIGTERM, an error here) also
        # stops the launcher's workers instead of leaving them computing
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
        try:
            output, _ = proc.communicate()
        except BaseException:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            raise
        (workdir / "launcher.log").write_text(output)
        if proc.returncode != 0:
            raise LaunchError(_launch_error(self.name, output, workdir))


class LaunchError(RuntimeError):
    """A wave's multirun failed to start or a job failed; the message is one line."""


def _launch_error(name: str, output: str, workdir: Path) -> str:
    lines = [x.strip() for x in output.splitlines() if x.strip()]
    hint = next((x for x in reversed(lines) if x.startswith("error:")), None)
    if hint:
        return hint.removeprefix("error:").strip()
    last = lines[-1] if lines else "no output"
    return (f"launcher={name} failed: {last[:300]} (full log: {workdir / 'launcher.log'}; "
            "check the launcher's settings, e.g. hydra.launcher.partition)")


# =============================================================================================
# The runner
# =============================================================================================


class Progress:
    """A tqdm bar on a terminal; elsewhere (nohup, Slurm, a pipe) a log line per tenth of the work,
    with counts and the elapsed time, so a job's log shows how far it got."""

    def __init__(self, total: int, what: str = "stages"):
        self.total, self.what, self.done = int(total), what, 0
        self.t0 = time.perf_counter()
        self.bar = None
        self.next_log = 1

    def __enter__(self) -> Progress:
        if self.total and sys.stderr.isatty():
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, unit="stage", leave=False)
        return self

    def step(self, label: str = "") -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.set_description(label)
            self.bar.update()
        elif self.done >= self.next_log * self.total / 10 or self.done == self.total:
            self.next_log = int(10 * self.done / self.total) + 1
            log.info(f"{self.done}/{self.total} {self.what} computed "
                     f"({time.perf_counter() - self.t0:.0f} s)")

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()


@dataclass
class Status:
    """Which nodes of a request are in the cache and which would run."""

    cached: list[Node]
    pending: list[Node]

    def table(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for kind, nodes in (("cached", self.cached), ("pending", self.pending)):
            for n in nodes:
                out.setdefault(n.stage, {"cached": 0, "pending": 0})[kind] += 1
        return dict(sorted(out.items()))


def status(cache: Cache, targets: Iterable[Node]) -> Status:
    """Cached and pending nodes of the targets' closure (nothing is computed or written)."""
    cached, pending = [], []
    for n in closure(targets):
        (cached if cache.lookup(n.stage, n.key) is not None else pending).append(n)
    return Status(cached, pending)


@dataclass
class Outcome:
    """What `run` returns: every node's entry (key -> Entry) and the counts. With `cache` (a run
    with ``needed_only``), an entry not looked up yet is looked up (and verified) when read."""

    entries: dict[str, Entry]
    counter: Counter
    seconds: float = 0.0
    cache: Cache | None = None

    def __getitem__(self, n: Node) -> Entry:
        entry = self.entries.get(n.key)
        if entry is None and self.cache is not None:
            entry = self.cache.lookup(n.stage, n.key)
            if entry is None:
                raise LaunchError(f"stage {n.stage} ({n.key[:12]}) is not in the cache (removed while "
                                  "this command ran?): run the command again")
            self.entries[n.key] = entry
            self.counter.add(n, False)
        if entry is None:
            raise KeyError(n.key)
        return entry

    @property
    def computed_keys(self) -> set[str]:
        return self.counter.computed_keys


def _needed(cache: Cache, targets: list[Node], counter: Counter) -> tuple[dict[str, Entry], list[Node]]:
    """(the entries found, the nodes to compute in closure order) when a node's inputs are looked
    up only if the node itself is missing: a node's key holds its inputs' keys, so a cached node
    needs nothing of them."""
    done: dict[str, Entry] = {}
    missing: list[Node] = []
    seen: set[str] = set()
    stack = targets[::-1]
    while stack:
        n = stack.pop()
        if n.key in seen:
            continue
        seen.add(n.key)
        hit = cache.lookup(n.stage, n.key)
        if hit is None:
            missing.append(n)
            stack.extend(child for _, child in sorted(n.inputs.items(), reverse=True))
        else:
            done[n.key] = hit
            counter.add(n, False)
    return done, closure(missing, known=done)


def run(cache: Cache, targets: Iterable[Node], launcher: Launcher | None = None,
        workdir: Path | None = None, needed_only: bool = False) -> Outcome:
    """Compute every node the targets need that is not cached; the entries of all of them.

    launcher : where the waves run (default: in this process).
    workdir : where a launcher's plans and logs go (default <cache>/.graph/<time>).
    needed_only : look up (and verify) only the targets and, for a missing node, its inputs; the
        entries of the others are looked up when the Outcome is read for them. For callers that
        read few of the entries (the reports: the trials tables); the counts then cover the
        nodes looked up.
    """
    t0 = time.perf_counter()
    launcher = launcher or Launcher()
    targets = list(targets)
    counter = Counter()
    if needed_only:
        done, pending = _needed(cache, targets, counter)
    else:
        done, pending = {}, []
        for n in closure(targets):
            hit = cache.lookup(n.stage, n.key)
            if hit is None:
                pending.append(n)
            else:
                done[n.key] = hit
                counter.add(n, False)
    if launcher.name is None:  # in this process: one pass in closure order, no plan file
        with Progress(len(pending)) as progress:
            ensure_all(cache, pending, done, counter, progress.step)
    else:
        workdir = workdir or cache.root / ".graph" / time.strftime("%Y%m%d-%H%M%S")
        local = [n for n in pending if STAGES[n.stage].local]
        remote = [n for n in pending if not STAGES[n.stage].local]
        all_waves = waves(remote)
        for w, wave in enumerate(all_waves):
            parts = deal(chain_ends(wave), launcher.n_parts)
            t_wave = time.perf_counter()
            launcher.run(plan_document(parts, cache.root), workdir / f"wave{w}")
            log.info(f"wave {w + 1}/{len(all_waves)} on launcher={launcher.name}: {len(wave)} stage(s) in "
                     f"{len(parts)} job(s) done in {time.perf_counter() - t_wave:.0f} s "
                     f"({time.perf_counter() - t0:.0f} s so far)")
            for n in wave:
                hit = cache.lookup(n.stage, n.key)
                if hit is None:
                    raise LaunchError(f"stage {n.stage} ({n.key[:12]}) is missing after its wave ran "
                                      f"on launcher={launcher.name}; see {workdir / f'wave{w}'}")
                done[n.key] = hit
                counter.add(n, True)
        for n in local:  # in closure order: their inputs are done, or computed here
            ensure(cache, n, done, counter)
    return Outcome(done, counter, time.perf_counter() - t0, cache if needed_only else None)
