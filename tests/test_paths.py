"""Names taken from the config become one file or folder name under paths.out, never a path."""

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
