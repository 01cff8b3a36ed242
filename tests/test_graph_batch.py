"""Batched stages (graph.batched): the missing nodes of one batch key are computed together, each
still an entry of its own with the bytes the stage's own function writes; the nodes that read
them come after; a batch's nodes start a wave of their own and go to one part."""

import os

from pipeline import graph
from pipeline.cache import Cache

CALLS: list[tuple] = []


@graph.stage("test_batch_src", version=1, sources=("pipeline.graph",))
def _src(params, inputs, out):
    (out / "v.txt").write_text(str(params["v"]))
    return ["v.txt"]


@graph.stage("test_batch_sq", version=1, sources=("pipeline.graph",))
def _sq(params, inputs, out):
    CALLS.append(("one", params["group"]))
    v = int(inputs["src"].file("v.txt").read_text())
    (out / "sq.txt").write_text(f"{params['group']}:{v * v}")
    return ["sq.txt"]


@graph.batched("test_batch_sq", key=lambda params: None if params["group"] == "alone" else params["group"])
def _sq_batch(params_list, inputs_list):
    CALLS.append(("batch", len(params_list)))
    values = [int(i["src"].file("v.txt").read_text()) for i in inputs_list]

    def writer(p, v):
        def write(out):
            (out / "sq.txt").write_text(f"{p['group']}:{v * v}")
            return ["sq.txt"]
        return write
    return [writer(p, v) for p, v in zip(params_list, values, strict=True)]


@graph.stage("test_batch_sum", version=1, sources=("pipeline.graph",))
def _sum(params, inputs, out):
    total = sum(int(e.file("sq.txt").read_text().split(":")[1]) for e in inputs.values())
    (out / "sum.txt").write_text(str(total))
    return ["sum.txt"]


def _graph(n=5, groups=("g",)):
    sq = [graph.node("test_batch_sq", {"group": g}, {"src": graph.node("test_batch_src", {"v": v})})
          for g in groups for v in range(n)]
    return sq, graph.node("test_batch_sum", {}, {f"i{k}": s for k, s in enumerate(sq)})


def _files(cache, nodes):
    return [cache.lookup(n.stage, n.key).file("sq.txt").read_bytes() for n in nodes]


def test_a_batch_writes_the_entries_the_stage_writes_one_by_one(tmp_path, monkeypatch):
    CALLS.clear()
    sq, total = _graph(groups=("g", "h", "alone"))
    batched = Cache(tmp_path / "a")
    out = graph.run(batched, [total])
    assert out[total].file("sum.txt").read_text() == str(3 * sum(v * v for v in range(5)))
    assert sorted(CALLS) == [("batch", 5), ("batch", 5)] + [("one", "alone")] * 5
    assert out.counter.by_stage["test_batch_sq"] == {"computed": 15, "cached": 0}
    monkeypatch.setattr(graph, "STAGES", {**graph.STAGES, "test_batch_sq": graph.replace(
        graph.STAGES["test_batch_sq"], batch=None, batch_key=None)})
    CALLS.clear()
    alone = Cache(tmp_path / "b")
    graph.run(alone, [total])
    assert sorted(CALLS) == sorted(("one", g) for g in ("g", "h", "alone") for _ in range(5))
    assert _files(batched, sq) == _files(alone, sq)
    profiled = [(tmp_path / "a" / "test_batch_sq" / ".profile" / f"{n.key}.json").exists() for n in sq]
    assert all(profiled)


def test_a_batch_computes_only_what_is_missing_and_at_most_batch_size(tmp_path, monkeypatch):
    CALLS.clear()
    cache = Cache(tmp_path)
    sq, total = _graph(n=7)
    graph.run(cache, sq[:2])  # two cached already: the batch takes the other five
    monkeypatch.setattr(graph, "BATCH_SIZE", 3)
    CALLS.clear()
    graph.run(cache, [total])
    assert CALLS == [("batch", 3), ("batch", 2)]


def test_batched_nodes_form_their_own_wave_and_one_part():
    sq, total = _graph(n=6, groups=("g", "h"))
    pending = graph.closure([total])
    waves = graph.waves([n for n in pending if n.stage != "test_batch_sum"])
    assert [sorted({n.stage for n in w}) for w in waves] == [["test_batch_src"], ["test_batch_sq"]]
    parts = graph.deal(graph.chain_ends(waves[1]), 32)
    assert len(parts) == 2 and [{n.params["group"] for n in p} for p in parts] == [{"g"}, {"h"}]
    alone = graph.deal([n for n in pending if n.stage == "test_batch_src"], 4)
    assert [len(p) for p in alone] == [2, 2, 1, 1]  # six unbatched nodes (shared by both groups): round robin


def test_a_wave_is_dealt_into_parts_per_joblib_worker_and_32_for_a_cluster():
    # each part is one Hydra job, whose config Hydra composes twice: joblib gets a few parts per
    # worker (hydra.launcher.n_jobs, from an override or conf/launcher/joblib.yaml), a cluster 32
    from omegaconf import OmegaConf

    from pipeline.paths import CONF_DIR

    conf_jobs = OmegaConf.load(CONF_DIR / "launcher" / "joblib.yaml").hydra.launcher.n_jobs
    assert graph.Launcher("joblib").n_parts == graph.PARTS_PER_WORKER * conf_jobs
    assert graph.Launcher("joblib", ("hydra.launcher.n_jobs=5",)).n_parts == 5 * graph.PARTS_PER_WORKER
    assert graph.Launcher("joblib", ("hydra.launcher.n_jobs=-1",)).n_parts == \
        graph.PARTS_PER_WORKER * (os.cpu_count() or 1)
    assert graph.Launcher("submitit_slurm").n_parts == 32
    assert graph.Launcher("joblib", parts=3).n_parts == 3  # --parts wins
    assert graph.Launcher().n_parts == 1  # in this process
