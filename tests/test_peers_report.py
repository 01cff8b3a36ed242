"""The peers report (`python -m pipeline.report.peers`) on its tiny budget: every row is
present, the methods of a row learn from the same batch, the report renders from its data
alone, and a rerun computes nothing."""

import json
import shutil

import numpy as np
import polars as pl
import pytest

from pipeline import graph
from pipeline.cache import Cache
from pipeline.report import peer_stages, peers
from pipeline.report.reproduce import load_spec


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("peers")
    reports = peers.peers(out, "peers_tiny")
    return out, reports


def _expected_rows(spec):
    venv = peer_stages.peers_available()
    rows = []
    paper_methods = ("LWLSPI", "FQI", "FQI-h") if spec.fqi.horizon_matched else ("LWLSPI", "FQI")
    for label, n, n_peer, methods in [("pendulum", t.trials, t.peer_trials, paper_methods) for t in spec.paper] + \
            [(str(t.env), t.trials, t.peer_trials, ("LWLSPI", "FQI")) for t in spec.gym]:
        rows += [(label, m, i) for m in methods for i in range(int(n))]
        if venv:
            rows += [(label, str(m), i) for m in spec.peers.methods for i in range(int(n_peer))]
    return sorted(rows)


def test_every_row_is_present_and_scored(tiny):
    _, reports = tiny
    spec = load_spec("peers_tiny")
    trials = pl.read_parquet(reports / peers.DATA / "trials.parquet")
    got = sorted(zip(trials["task"].to_list(), trials["method"].to_list(), trials["trial"].to_list(), strict=True))
    assert got == _expected_rows(spec)
    assert trials["failed"].null_count() == len(trials), trials.filter(pl.col("failed").is_not_null())
    gym_rows = trials.filter(pl.col("task") == "Pendulum-v1")
    assert np.all(np.isfinite(gym_rows["return"].to_numpy()))
    md = (reports / "peers.md").read_text()
    for label in ("### pendulum", "### Pendulum-v1", "| LWLSPI |", "FQI (extra trees", "FQI-h (the same",
                  "Pendulum-v1: the issue's target"):
        assert label in md
    assert (reports / "peers.png").stat().st_size > 0 and (reports / "peers.pdf").stat().st_size > 0
    timing = json.loads((reports / "timing.json").read_text())
    assert "reproduce_peers_tiny_fit_seconds" in timing
    assert "seconds" not in md.split("## Results")[1]  # no wall time is rendered


def test_methods_of_a_row_share_the_batch(tiny):
    out, _ = tiny
    spec = load_spec("peers_tiny")
    rows = peers.plan_nodes(spec, (f"paths.out={out}",))
    for r in rows.values():
        lw_data = [n.inputs["data"] for n in r["FQI"]]
        assert [n.inputs["data"].key for n in r.get("FQI-h", r["FQI"])] == [n.key for n in lw_data]
        if r["kind"] == "sim":  # FQI reads the noise dataset that LWLSPI's fit of the same trial reads
            assert [n.key for n in lw_data] == [f.inputs["data"].key for f in r["fit"]]
        else:
            assert [n.key for n in lw_data] == [n.inputs["data"].key for n in r["LWLSPI"]]
        for m in ("td3+bc", "iql", "cql"):
            for i, n in enumerate(r.get(m, [])):
                assert n.inputs["data"].key == lw_data[i].key
    assert len({n.inputs["data"].key for n in rows["Pendulum-v1"]["FQI"]}) == len(rows["Pendulum-v1"]["FQI"])
    # FQI-h (paper tasks only) differs from FQI by its discount alone: the LWLSPI fit's per sample
    (fh,), (fq,) = rows["pendulum"]["FQI-h"][:1], rows["pendulum"]["FQI"][:1]
    assert fh.params["fqi"]["gamma"] == rows["pendulum"]["fit"][0].params["model"]["gamma_sample"] != fq.params["fqi"]["gamma"]
    assert {k: v for k, v in fh.params["fqi"].items() if k != "gamma"} == {k: v for k, v in fq.params["fqi"].items() if k != "gamma"}
    assert "FQI-h" not in rows["Pendulum-v1"]


def test_render_from_data_alone_and_rerun_computes_nothing(tiny):
    out, reports = tiny
    before = (reports / "peers.md").read_bytes()
    copy = out / "copy"
    shutil.copytree(reports / peers.DATA, copy / peers.DATA)
    peers.render(copy)  # no cache, no spec: the data folder only
    assert (copy / "peers.md").read_bytes() == before
    spec = load_spec("peers_tiny")
    rows = peers.plan_nodes(spec, (f"paths.out={out}",))
    status = graph.status(Cache(out / ".cache"), peers._targets(rows))
    assert status.pending == []
    peers.peers(out, "peers_tiny")
    assert (reports / "peers.md").read_bytes() == before
    timing = json.loads((reports / "timing.json").read_text())
    assert timing["reproduce_peers_peers_tiny"]["stages_computed"] == 0


def test_missing_peers_venv_names_the_fix(tmp_path, monkeypatch):
    monkeypatch.setattr(peer_stages, "PEERS_PYTHON", tmp_path / "nope" / "python")
    with pytest.raises(peer_stages.PeersVenvMissing, match="make peers-venv"):
        peer_stages.peer_trial({"method": "iql"}, {}, tmp_path)


def test_available_renders_every_row_and_marks_the_missing(tmp_path):
    reports = peers.peers(tmp_path, "peers_tiny", available=True)  # an empty cache: nothing computed
    trials = pl.read_parquet(reports / peers.DATA / "trials.parquet")
    got = sorted(zip(trials["task"].to_list(), trials["method"].to_list(), trials["trial"].to_list(), strict=True))
    assert got == _expected_rows(load_spec("peers_tiny"))
    assert set(trials["failed"].to_list()) == {peers.NOT_RUN}
    assert "not run" in (reports / "peers.md").read_text()
    assert not (tmp_path / ".cache").exists() or not any((tmp_path / ".cache").glob("*/*"))


def test_a_missing_simulator_is_one_line_naming_the_interpreter(tmp_path, monkeypatch, capsys):
    """Under .venv-peers (no MuJoCo) gymnasium raises DependencyNotInstalled for the MuJoCo tasks:
    one line and exit 2, naming the fix, not gymnasium's traceback."""
    from gymnasium.error import DependencyNotInstalled

    def no_mujoco(*a, **k):
        raise DependencyNotInstalled("MuJoCo is not installed, run `pip install \"gymnasium[mujoco]\"`")

    monkeypatch.setattr(peers, "peers", no_mujoco)
    assert peers.main(["--out", str(tmp_path), "--available"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: MuJoCo is not installed") and "the main .venv" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(("n_steps", "label"), [(20, "d3rlpy IQL (20 steps)"), (3000, "d3rlpy IQL (3k steps)"),
                                                (3500, "d3rlpy IQL (3.5k steps)")])
def test_a_peer_label_gives_the_real_step_count(n_steps, label):
    # n_steps // 1000 labelled a 20-step run "(0k steps)" and 3500 "(3k steps)"; 3000 keeps its bytes
    from pipeline.report.peers import _method_label

    assert _method_label({"fqi": {}, "peers": {"n_steps": n_steps}}, "iql") == label


def test_available_after_a_complete_run_claims_no_partial_run(tiny):
    out, reports = tiny
    peers.peers(out, "peers_tiny", available=True)  # the cache holds every entry: nothing is missing
    text = (reports / "peers.md").read_text()
    assert "A partial run" not in text and "not run" not in text


def test_peers_asked_for_without_their_venv_are_refused_before_any_stage(tmp_path, monkeypatch):
    """only_if_venv: false and no .venv-peers: every other stage ran (39 min on the full budget),
    then the peer stage's traceback, exit 1. Now one line before anything is planned."""
    from pipeline.config import ConfigError

    monkeypatch.setattr(peer_stages, "PEERS_PYTHON", tmp_path / "nope" / "python")
    budget = tmp_path / "mine.yaml"
    budget.write_text("defaults: peers_tiny\npeers: {only_if_venv: false}\n")
    with pytest.raises(ConfigError, match=r"asks for the d3rlpy peers \(td3\+bc\).*make peers-venv.*only_if_venv"):
        peers.peers(tmp_path, str(budget))
    assert not (tmp_path / ".cache").exists() or not any((tmp_path / ".cache").glob("*/*"))


def test_peers_left_out_for_want_of_their_venv_are_said(tmp_path, monkeypatch, capsys):
    """peers_tiny (only_if_venv: true) without .venv-peers dropped td3+bc without a word, and the
    report still named d3rlpy in its title and its tuning effort."""
    monkeypatch.setattr(peer_stages, "PEERS_PYTHON", tmp_path / "nope" / "python")
    reports = peers.peers(tmp_path, "peers_tiny", available=True)
    text = (reports / "peers.md").read_text()
    assert "The d3rlpy peers (td3+bc) are left out" in text and "left out" in capsys.readouterr().err
    assert "and d3rlpy" not in text.splitlines()[0] and "- **d3rlpy**" not in text
    assert "Nothing run yet" in text and "stopped for time" not in text
