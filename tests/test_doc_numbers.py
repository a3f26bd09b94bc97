"""The numbers the README and the docs quote: every marked span equals what its committed file gives, the
README quotes no result outside a span, every other page names the commit its numbers were measured at, and
the README and the docs read in short paragraphs (scripts/doc_numbers.py)."""
import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("doc_numbers", ROOT / "scripts" / "doc_numbers.py")
dn = importlib.util.module_from_spec(spec)
spec.loader.exec_module(dn)


def test_every_quoted_number_matches_its_file():
    assert dn.check() == []
    readme = (ROOT / "README.md").read_text()
    assert len(list(dn.SPAN.finditer(readme))) >= 10 and dn.BLOCK.search(readme)  # the README quotes, not types


@pytest.fixture
def copy(tmp_path, monkeypatch):
    """The pages and the files they quote, in a scratch tree the checker reads instead of the checkout."""
    for name in ("README.md", "docs", "results", "agents"):
        src = ROOT / name
        (shutil.copytree(src, tmp_path / name, ignore=shutil.ignore_patterns("*.safetensors"))
         if src.is_dir() else shutil.copy(src, tmp_path / name))
    monkeypatch.setattr(dn, "ROOT", tmp_path)
    return tmp_path


def test_a_deliberate_edit_fails_the_check_with_one_line_naming_the_file(copy):
    readme = copy / "README.md"
    text = readme.read_text()
    m = next(m for m in dn.SPAN.finditer(text) if m["text"] == "0/20")
    line = text.count("\n", 0, m.start()) + 1
    readme.write_text(text[:m.start()] + m.group(0).replace("-->0/20<", "-->3/20<") + text[m.end():])
    assert dn.check() == [f"README.md:{line}: quotes '3/20', {m['spec'].split()[0]} {m['spec'].split()[1]} gives '0/20'"]
    # a number typed into the README without a file behind it
    readme.write_text(text + "\nThe patch fails the car in 7/10 episodes, 1.8x faster.\n")
    got = dn.check()
    assert [g.split(": ", 1)[1] for g in got] == [
        "quotes '7/10' outside a span: no committed file holds it (mark it <!--n FILE PATH FORMAT-->...<!--/n-->)",
        "quotes '1.8x' outside a span: no committed file holds it (mark it <!--n FILE PATH FORMAT-->...<!--/n-->)"]
    # the file changes under the page: the span is now stale
    readme.write_text(text)
    main_job = copy / "results" / "main-job.json"
    main_job.write_text(main_job.read_text().replace('"failures": 0', '"failures": 2', 1))
    assert any("gives '2/20'" in g for g in dn.check())


def test_spans_that_point_nowhere_and_pages_that_name_no_commit_are_refused(copy):
    page = copy / "docs" / "trust.md"
    text = page.read_text()
    page.write_text(text + "\n<!--n results/main-job.json conditions.nope.failures-->1<!--/n--> and "
                    "<!--n ../outside.json a-->1<!--/n--> and <!--n results/main-job.json provenance.commit-->x<!--/n-->\n")
    got = [g for g in dn.check() if g.startswith("docs/trust.md")]
    assert len(got) == 3 and "'nope': not a key" in got[0] and "is not a file of the repository" in got[1]
    assert "provenance.commit is" in got[2] and "not a number" in got[2]
    stripped = dn.MEASURED_AT.sub("", text).replace("*Numbers on this page were measured at commit", "*")
    page.write_text(stripped)
    assert [g for g in dn.check() if g.startswith("docs/trust.md")] == [
        "docs/trust.md: quotes numbers outside spans and names no commit they were measured at (a line 'Numbers "
        "on this page were measured at commit `abc1234`')"]


def test_write_regenerates_a_stale_span_and_the_script_says_so_in_one_line(copy):
    readme = copy / "README.md"
    text = readme.read_text()
    readme.write_text(text.replace("-->0/20<!--/n-->", "-->9/20<!--/n-->", 1))
    assert dn.write() == 1 and readme.read_text() == text
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "doc_numbers.py"), "--check"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0 and "every span matches its file" in r.stdout and "Traceback" not in r.stderr


def test_the_readme_and_the_docs_read_in_short_paragraphs():
    words = dn.paragraph_words((ROOT / "README.md").read_text())
    assert words and max(words) <= 120, f"README.md: a paragraph of {max(words)} words (at most 120)"
    for page in sorted((ROOT / "docs").glob("*.md")):
        w = dn.paragraph_words(page.read_text())
        assert not w or max(w) <= 150, f"{page.name}: a paragraph of {max(w)} words (at most 150)"
    assert dn.paragraph_words("one two\n\n| a | b |\n|---|---|\n\n- x y z\n\n```\nw w w\n```\n\nthree") == [2, 1]


def test_a_quoted_table_is_checked_whole_and_rewritten_from_its_file(copy):
    page = copy / "docs" / "trust.md"
    text = page.read_text()
    m = next(m for m in dn.TABLE.finditer(text) if m["file"] == "results/fault-trials.json")
    assert m["text"].startswith("| command | trials |") and "| `bench` |" in m["text"]  # quoted, not empty
    line = text.count("\n", 0, m.start()) + 1
    edited = text[:m.start()] + m.group(0).replace("| `bench` |", "| `bench` (a cell edited by hand) |") + text[m.end():]
    page.write_text(edited)
    assert [g for g in dn.check() if g.startswith("docs/trust.md")] == [
        f"docs/trust.md:{line}: the block differs from results/fault-trials.json table"]
    assert dn.write() == 1 and page.read_text() == text
