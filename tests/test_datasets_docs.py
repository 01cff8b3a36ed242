"""The runnable examples of docs/datasets.md, each in a fresh folder, as a user would run them.

A fenced ```bash or ```python block right after a line ``<!-- example: NAME -->`` belongs to
example NAME; the blocks of one example run in order in one temporary folder.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "datasets.md"
_BLOCK = re.compile(r"<!-- example: ([\w-]+) -->\s*\n```(bash|python)\n(.*?)\n```", re.S)


def examples() -> dict[str, list[tuple[str, str]]]:
    out: dict[str, list[tuple[str, str]]] = {}
    for name, lang, code in _BLOCK.findall(DOC.read_text()):
        out.setdefault(name, []).append((lang, code))
    return out


def test_the_doc_has_the_examples():
    found = examples()
    assert {"generated", "ros2", "minari", "gym"} <= set(found), sorted(found)
    # every marker is followed by a block that the pattern picked up
    assert DOC.read_text().count("<!-- example:") == sum(len(v) for v in found.values())


@pytest.mark.parametrize("name", ["generated", "ros2", "minari", "gym"])
def test_example_runs(tmp_path, name):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "HOME": str(tmp_path / "home"), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    env.pop("MINARI_DATASETS_PATH", None)
    for i, (lang, code) in enumerate(examples()[name]):
        if lang == "python":
            script = tmp_path / f"block{i}.py"
            script.write_text(code + "\n")
            cmd = [sys.executable, str(script)]
        else:
            cmd = ["bash", "-euo", "pipefail", "-c", code]
        done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, f"{name} block {i} ({lang}) failed:\n{done.stdout}\n{done.stderr}"
    assert not (tmp_path / "home" / ".minari").exists()
    if name == "ros2":
        assert list(tmp_path.glob("outputs/**/policies/ros2_pendulum*.npz"))
