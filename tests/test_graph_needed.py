"""graph.run(needed_only=True), as the reports run it: a cached node's inputs are not looked up
(its key holds theirs), a missing node's are, and an entry not looked up is verified when read."""

import shutil

import pytest

from pipeline import graph
from pipeline.cache import Cache

CALLS: list[str] = []


@graph.stage("test_needed_a", version=1, sources=("pipeline.graph",))
def _a(params, inputs, out):
    CALLS.append("a")
    (out / "a.txt").write_text(str(params["v"]))
    return ["a.txt"]


@graph.stage("test_needed_b", version=1, sources=("pipeline.graph",))
def _b(params, inputs, out):
    CALLS.append("b")
    (out / "b.txt").write_text(inputs["a"].file("a.txt").read_text() + "b")
    return ["b.txt"]


@pytest.fixture
def chain(tmp_path, monkeypatch):
    CALLS.clear()
    a = graph.node("test_needed_a", {"v": 1})
    b = graph.node("test_needed_b", {}, {"a": a})
    looked: list[str] = []
    real = Cache.lookup

    def lookup(self, stage, key):
        looked.append(stage)
        return real(self, stage, key)
    monkeypatch.setattr(Cache, "lookup", lookup)
    return tmp_path / ".cache", a, b, looked


def test_a_cached_node_is_found_without_its_inputs(chain):
    root, a, b, looked = chain
    first = graph.run(Cache(root), [b], needed_only=True)
    assert CALLS == ["a", "b"] and first[b].file("b.txt").read_text() == "1b"
    looked.clear()
    again = graph.run(Cache(root), [b], needed_only=True)
    assert CALLS == ["a", "b"] and looked == ["test_needed_b"]
    assert again.counter.by_stage == {"test_needed_b": {"computed": 0, "cached": 1}}
    assert again[a].file("a.txt").read_text() == "1" and looked == ["test_needed_b", "test_needed_a"]
    assert again.counter.cached == 2  # read, so looked up and counted
    looked.clear()
    graph.run(Cache(root), [b])  # the default looks up the whole closure
    assert sorted(looked) == ["test_needed_a", "test_needed_b"]


def test_a_removed_input_of_a_cached_node_is_not_recomputed(chain):
    root, a, b, _ = chain
    graph.run(Cache(root), [b], needed_only=True)
    shutil.rmtree(root / a.stage / a.key)
    outcome = graph.run(Cache(root), [b], needed_only=True)
    assert CALLS == ["a", "b"] and outcome[b].file("b.txt").read_text() == "1b"
    with pytest.raises(graph.LaunchError, match="test_needed_a .* is not in the cache"):
        outcome[a]
    graph.run(Cache(root), [b])  # the default computes every missing node of the closure
    assert CALLS == ["a", "b", "a"]


def test_a_missing_node_is_computed_from_its_cached_inputs(chain):
    root, a, b, looked = chain
    graph.run(Cache(root), [b], needed_only=True)
    shutil.rmtree(root / b.stage / b.key)
    looked.clear()
    outcome = graph.run(Cache(root), [b], needed_only=True)
    assert CALLS == ["a", "b", "b"] and outcome[b].file("b.txt").read_text() == "1b"
    assert outcome.counter.by_stage == {"test_needed_a": {"computed": 0, "cached": 1},
                                        "test_needed_b": {"computed": 1, "cached": 0}}
