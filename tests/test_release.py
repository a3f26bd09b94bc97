"""The release: one version (uniada_sim.__version__, read by pyproject), a changelog whose newest section is
that version with a date, a licence the package metadata names."""
import re
import tomllib
from importlib import metadata
from pathlib import Path

import uniada_sim

ROOT = Path(__file__).resolve().parents[1]


def test_the_version_lives_in_one_place_and_the_installed_metadata_agrees():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "version" not in project and project["dynamic"] == ["version"]
    assert re.fullmatch(r"\d+\.\d+\.\d+", uniada_sim.__version__)
    assert metadata.version("uniada-sim") == uniada_sim.__version__, "reinstall: pip install -e ."
    assert metadata.metadata("uniada-sim")["License-Expression"] == project["license"] == "MIT"


def test_the_changelog_names_each_version_with_its_date_newest_first():
    text = (ROOT / "CHANGELOG.md").read_text()
    versions = re.findall(r"^## (\d+\.\d+\.\d+) — (\d{4}-\d{2}-\d{2})", text, re.M)
    assert versions[0][0] == uniada_sim.__version__ and [v for v, _ in versions] == ["0.2.0", "0.1.0"]
    assert versions[0][1] >= versions[1][1]


def test_the_licence_is_mit_and_the_readme_says_what_is_not_ours():
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    readme = (ROOT / "README.md").read_text()
    assert "MIT ([LICENSE](LICENSE))" in readme and "No code of the UniAda authors is copied" in readme


def test_a_new_version_alone_keeps_resumable_rows():
    """The code fingerprint in every resume key hashes the sources, not the version string: a release of
    unchanged code reuses its rows; changed code is named as what changed (tests/test_bench.py)."""
    from uniada_sim.storage import artifact

    before = artifact.code_fingerprint()
    old = uniada_sim.__version__
    try:
        uniada_sim.__version__ = "9.9.9"
        artifact._CODE = None
        assert artifact.code_fingerprint() == before
    finally:
        uniada_sim.__version__ = old
        artifact._CODE = None
