"""Names taken from the config become one file or folder name under paths.out, never a path."""

from pathlib import Path
from types import SimpleNamespace

import pytest

from pipeline import records
from pipeline.paths import Paths, safe_name

ESCAPES = ["../x", "../../x", "/elsewhere/x", "a/b", ".hidden", ".", "..", "", "x" * 201,
           "name with space", "tab\there", "new\nline", "back\\slash", "~user", "$HOME", "é"]


@pytest.mark.parametrize("name", ["pendulum", "door_pull", "my.run", "a-b", "noise=0.1,seed=2", "x@y", "A1+B2"])
def test_plain_names_are_kept(name):
    assert safe_name(name) == name


@pytest.mark.parametrize("name", ESCAPES)
def test_names_that_could_escape_or_hide_are_refused_with_the_fix(name):
    with pytest.raises(ValueError, match=r"cannot be a file name under paths.out: use letters, digits"):
        safe_name(name, "run name")


@pytest.mark.parametrize("name", ["../x", "/elsewhere/x", ".x"])
def test_the_latest_report_and_exported_datasets_are_sanitised(tmp_path, name):
    paths = Paths.under(tmp_path)
    with pytest.raises(ValueError, match="run name"):
        paths.report_dir(name)
    with pytest.raises(ValueError, match="task name"):
        paths.dataset_export(name, "0" * 64)
    assert paths.report_dir("pendulum") == tmp_path / "reports" / "latest" / "pendulum"
    assert paths.dataset_export("pendulum", "ab" * 32).parent == tmp_path / "datasets" / "pendulum"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["../x", "/elsewhere/p"])
def test_a_policy_file_name_is_sanitised(tmp_path, name):
    """keep_outputs names policies/<label>.npz after the task label: refused before any link."""
    res = SimpleNamespace(label=name, task="from_dataset", entries=[], summary={}, trials=None)
    with pytest.raises(ValueError, match="task label"):
        records.keep_outputs(tmp_path / "run", res)
    assert list(tmp_path.iterdir()) == []


def test_every_default_folder_is_under_paths_out(tmp_path):
    paths = Paths.under(tmp_path)
    for folder in (paths.cache, paths.datasets, paths.reports, paths.runs, paths.run_table.parent):
        assert tmp_path.resolve() in folder.parents


def test_clearing_a_run_folder_removes_only_the_pipelines_own_outputs(tmp_path):
    """Before a run writes into a folder an earlier run used, records.clear_outputs removes the
    pipeline's files and folders there and nothing else: not Hydra's .hydra/, not the log, not a
    user's file, and never what a symlinked policies/ points to."""
    run = tmp_path / "run"
    (run / "rollouts" / "a" / "trial0").mkdir(parents=True)
    (run / ".hydra").mkdir()
    kept = tmp_path / "elsewhere"
    kept.mkdir()
    (kept / "precious.npz").write_bytes(b"x")
    (run / "policies").symlink_to(kept, target_is_directory=True)
    for name in (*records.RUN_FILES, "pipeline.log", "notes.txt", "policies.txt"):
        (run / name).write_text("x")
    records.clear_outputs(run)
    assert sorted(p.name for p in run.iterdir()) == [".hydra", "notes.txt", "pipeline.log", "policies.txt"]
    assert (kept / "precious.npz").read_bytes() == b"x"


def test_metrics_paths_are_stored_relative_to_the_run_folder_and_found_from_it(tmp_path):
    run, moved = tmp_path / "a" / "run", tmp_path / "b" / "run"
    assert records.stored_path(str(run / "policies" / "p" / "trial0.npz"), run) == "policies/p/trial0.npz"
    assert records.stored_path("/elsewhere/x.npz", run) == "/elsewhere/x.npz" and records.stored_path(None, run) is None
    (moved / "policies" / "policies").mkdir(parents=True)
    (moved / "policies" / "policies" / "trial0.npz").write_bytes(b"x")
    assert records.resolve_output(moved, "policies/policies/trial0.npz") == moved / "policies/policies/trial0.npz"
    old = str(run / "policies" / "policies" / "trial0.npz")  # absolute, into the folder before it moved
    assert records.resolve_output(moved, old, run) == moved / "policies" / "policies" / "trial0.npz"
    assert records.resolve_output(moved, old) == moved / "policies" / "policies" / "trial0.npz"
    assert records.resolve_output(moved, "/elsewhere/x.npz") == Path("/elsewhere/x.npz")
    assert records.resolve_output(moved, None) is None


def test_the_git_revision_is_the_checkout_s_own_or_none(tmp_path, monkeypatch):
    """provenance's git revision: the project's when it is a git work tree of its own; None for
    an installed package, and for sources inside another repository (its HEAD is not theirs)."""
    import subprocess

    from pipeline import paths as P

    real = records.git_revision()
    assert (real["revision"] is not None) == (Path(P.PROJECT_ROOT) / ".git").exists()
    outer = tmp_path / "outer"
    (outer / "site-packages").mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(outer)], check=True)
    subprocess.run(["git", "-C", str(outer), "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q",
                    "--allow-empty", "-m", "x"], check=True)
    monkeypatch.setattr(P, "PROJECT_ROOT", outer / "site-packages")
    assert records.git_revision() == {"revision": None, "dirty": None}
    monkeypatch.setattr(P, "PROJECT_ROOT", outer)
    assert records.git_revision()["revision"] is not None  # its own work tree
    monkeypatch.setattr(P, "SOURCE_CHECKOUT", False)  # an installed package
    assert records.git_revision() == {"revision": None, "dirty": None}
