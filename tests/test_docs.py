"""The docs site: the Python API page's walk through runs as written, and ``mkdocs build --strict`` passes."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_api_page_runs_block_by_block(tmp_path, capsys):
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "api.md").read_text(), re.S)
    assert len(blocks) >= 3
    scope = {"OUT": tmp_path}
    for block in blocks:
        exec(compile(block, "docs/api.md", "exec"), scope)
    out = capsys.readouterr().out
    assert "episodes = 0: expected a whole number from 1 to 100000" in out and "steering ME" in out
    res = scope["res"]
    assert res.summary["clean"]["episodes"] == 2 and res.out == tmp_path / "cmp"


def test_mkdocs_builds_strict(tmp_path):
    pytest.importorskip("mkdocs", reason="the docs tools come with the dev extra")
    pytest.importorskip("mkdocstrings")
    exe = shutil.which("mkdocs") or str(Path(sys.executable).with_name("mkdocs"))
    out = subprocess.run([exe, "build", "--strict", "--site-dir", str(tmp_path / "site")], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    assert "uniada_sim.api.compare" in api and "Paired clean / attacked episodes" in api   # the reference, from docstrings
    assert (tmp_path / "site" / "frontier" / "index.html").is_file() and (tmp_path / "site" / "sweep-frontier.png").is_file()
