"""Every number the README and the docs quote, against the committed file that holds it.

A quoted number is written in Markdown as a marked span, shown as plain text wherever Markdown renders:

    <!--n results/ab-compare.json ratio .2f-->0.55<!--/n-->x
    <!--n docs/leaderboard/training-seeds.json rungs.0.rows.1.failures.2/rungs.0.rows.1.episodes-->7/10<!--/n-->

``FILE PATH [FORMAT] [x100|/60] [none=TEXT]``: a JSON file of the repository, a dotted path into it (list
items by index; ``A/B`` quotes two values as ``a/b``), a Python format spec (default: the value as JSON
writes it), ``x100`` to quote a fraction as a percentage or ``/60`` seconds as minutes, ``none=TEXT`` what a
null quotes as (else a null is an error).
No expression is evaluated. A printed answer is quoted whole, as a fenced ``text`` block between
``<!--lines FILE PATH-->`` and ``<!--/lines-->`` (PATH: a list of lines); a Markdown table a command
printed, as its lines between ``<!--table FILE PATH-->`` and ``<!--/table-->``.

    python scripts/doc_numbers.py --check     # exit 1, one line per span whose text differs from its file
    python scripts/doc_numbers.py --write     # rewrite every span's text from its file (the generator)
    python scripts/doc_numbers.py --claims    # the claims table: every result-like number on the checked
                                              # pages, where it is, which file holds it, whether it matches

Pages listed in ``SOURCED`` may quote a result-like number (a count k/n, a percentage, a ratio 1.5x, a time,
a p value, a distance or angle with decimals) only inside a span: ``--check`` fails on any other. The other
pages carry a line naming the commit their numbers were measured at (``MEASURED_AT``); ``--check`` fails when
that line is missing. tests/test_doc_numbers.py runs ``--check``.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPAN = re.compile(r"<!--n (?P<spec>.*?)-->(?P<text>.*?)<!--/n-->", re.S)
#: a fenced block quoted whole from a list of lines in a file (a command's printed answer)
BLOCK = re.compile(r"<!--lines (?P<file>\S+) (?P<path>\S+)-->\n```text\n(?P<text>.*?)```\n<!--/lines-->", re.S)
#: a Markdown table quoted whole from a list of lines in a file (a table a command printed)
TABLE = re.compile(r"<!--table (?P<file>\S+) (?P<path>\S+)-->\n(?P<text>.*?)<!--/table-->", re.S)
#: a number a reader would take for a measurement: k/n (not /255), a percentage (not an interval's level:
#: "95% interval"), a ratio, a duration, a p value, a signed or decimal distance, speed or angle
RESULT_LIKE = re.compile(
    r"(?<![\w./#-])(?:\d+/\d+(?![\d/])|\d+(?:\.\d+)?\s?%(?! interval| Wilson| confidence)|\d+(?:\.\d+)?x(?!\w)|\d+(?:\.\d+)?\s?(?:min|minutes|s|h)\b"
    r"|p\s?[=<]\s?\d[\d.e-]*|[+-]?\d+\.\d+\s?(?:°|m/s|m\b))")
#: pages whose every result-like number must sit in a span
SOURCED = ("README.md",)
#: the line a page whose numbers are not yet sourced carries: the commit they were measured at
MEASURED_AT = re.compile(r"Numbers on this page were measured at commit `([0-9a-f]{7,40})`")


def pages() -> list[Path]:
    out = [ROOT / "README.md"]
    out += sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "leaderboard.md")  # generated whole
    return out


def _code_masked(text: str) -> str:
    """``text`` with fenced and inline code replaced by spaces (offsets kept): commands are not claims."""
    def blank(m):
        return re.sub(r"[^\n]", " ", m.group(0))
    text = re.sub(r"```.*?```", blank, text, flags=re.S)
    return re.sub(r"`[^`\n]*`", blank, text)


def resolve(doc, path: str):
    node = doc
    for part in path.split("."):
        if isinstance(node, list):
            if not part.lstrip("-").isdigit() or not -len(node) <= int(part) < len(node):
                raise KeyError(f"{part!r}: not an index of a list of {len(node)}")
            node = node[int(part)]
        elif isinstance(node, dict):
            if part not in node:
                raise KeyError(f"{part!r}: not a key (keys: {', '.join(list(node)[:8])})")
            node = node[part]
        else:
            raise KeyError(f"{part!r}: {node!r} has no parts")
    return node


def render(spec: str) -> str:
    """The text a span's spec gives, from its file."""
    parts = spec.split()
    if len(parts) < 2:
        raise ValueError(f"span {spec!r}: expected FILE PATH [FORMAT] [x100]")
    file, path, rest = parts[0], parts[1], parts[2:]
    target = (ROOT / file).resolve()
    if ROOT not in target.parents or not target.is_file():
        raise ValueError(f"span {spec!r}: {file} is not a file of the repository")
    doc = json.loads(target.read_text())
    scale = 100 if "x100" in rest else 1 / 60 if "/60" in rest else 1
    none = next((r.split("=", 1)[1] for r in rest if r.startswith("none=")), None)
    fmt = next((r for r in rest if r not in ("x100", "/60") and not r.startswith("none=")), None)

    def one(p):
        v = resolve(doc, p)
        if v is None and none is not None:
            return none
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"span {spec!r}: {file}:{p} is {v!r}, not a number")
        v = v * scale
        return format(v, fmt) if fmt else json.dumps(v)

    return "/".join(one(p) for p in path.split("/"))


def render_lines(file: str, path: str) -> str:
    target = (ROOT / file).resolve()
    if ROOT not in target.parents or not target.is_file():
        raise ValueError(f"block {file}: not a file of the repository")
    lines = resolve(json.loads(target.read_text()), path)
    if not (isinstance(lines, list) and all(isinstance(x, str) for x in lines)):
        raise ValueError(f"block {file} {path}: not a list of lines")
    return "".join(x + "\n" for x in lines)


def spans(page: Path):
    text = page.read_text()
    for m in SPAN.finditer(text):
        yield m, text.count("\n", 0, m.start()) + 1


def check() -> list[str]:
    problems = []
    for page in pages():
        rel = page.relative_to(ROOT)
        for m, line in spans(page):
            try:
                want = render(m["spec"])
            except (ValueError, KeyError, json.JSONDecodeError) as err:
                problems.append(f"{rel}:{line}: {err}")
                continue
            if m["text"] != want:
                problems.append(f"{rel}:{line}: quotes {m['text']!r}, {m['spec'].split()[0]} "
                                f"{m['spec'].split()[1]} gives {want!r}")
        text = page.read_text()
        for m in [*BLOCK.finditer(text), *TABLE.finditer(text)]:
            line = text.count("\n", 0, m.start()) + 1
            try:
                want = render_lines(m["file"], m["path"])
            except (ValueError, KeyError, json.JSONDecodeError) as err:
                problems.append(f"{rel}:{line}: {err}")
                continue
            if m["text"] != want:
                problems.append(f"{rel}:{line}: the block differs from {m['file']} {m['path']}")
        if str(rel) in SOURCED:
            for claim, line in unsourced(text):
                problems.append(f"{rel}:{line}: quotes {claim!r} outside a span: no committed file holds it "
                                "(mark it <!--n FILE PATH FORMAT-->...<!--/n-->)")
        elif not MEASURED_AT.search(text) and RESULT_LIKE.search(_code_masked(SPAN.sub("", TABLE.sub("", text)))):
            problems.append(f"{rel}: quotes numbers outside spans and names no commit they were measured at "
                            "(a line 'Numbers on this page were measured at commit `abc1234`')")
    return problems


def unsourced(text: str) -> list[tuple[str, int]]:
    masked = _code_masked(SPAN.sub(lambda m: " " * len(m.group(0)), TABLE.sub(lambda m: " " * len(m.group(0)), text)))
    masked = re.sub(r"<!--.*?-->", lambda m: " " * len(m.group(0)), masked, flags=re.S)
    return [(m.group(0), text.count("\n", 0, m.start()) + 1) for m in RESULT_LIKE.finditer(masked)]


def paragraph_words(text: str) -> list[int]:
    """Words per prose paragraph (blocks between blank lines; not code, tables, lists, headings, images), the
    spans' markers not counted."""
    text = SPAN.sub(lambda m: m["text"], text)
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    out = []
    for block in re.split(r"\n\s*\n", text):
        lines = block.strip().splitlines()
        if not lines or all(ln.lstrip().startswith(("|", "- ", "* ", "#", "![", "<!--")) or re.match(r"\s*\d+\. ", ln)
                            or ln.startswith("  ") for ln in lines):
            continue
        out.append(len(block.split()))
    return out


def write() -> int:
    changed = 0
    for page in pages():
        text = page.read_text()
        new = SPAN.sub(lambda m: f"<!--n {m['spec']}-->{render(m['spec'])}<!--/n-->", text)
        new = BLOCK.sub(lambda m: f"<!--lines {m['file']} {m['path']}-->\n```text\n"
                                  f"{render_lines(m['file'], m['path'])}```\n<!--/lines-->", new)
        new = TABLE.sub(lambda m: f"<!--table {m['file']} {m['path']}-->\n{render_lines(m['file'], m['path'])}"
                                  "<!--/table-->", new)
        if new != text:
            from uniada_sim.atomic import write_text

            write_text(page, new)
            changed += 1
            print(f"rewrote {page.relative_to(ROOT)}")
    return changed


def _committed_values() -> dict[str, set[str]]:
    """Every number in the committed JSON result files, as the texts it could be quoted as."""
    import subprocess

    files = subprocess.run(["git", "ls-files", "*.json"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    out: dict[str, set[str]] = {}

    def walk(node, f):
        if isinstance(node, dict):
            for v in node.values():
                walk(v, f)
        elif isinstance(node, list):
            for v in node:
                walk(v, f)
        elif isinstance(node, (int, float)) and not isinstance(node, bool):
            for t in {f"{node:g}", f"{node:.0f}", f"{node:.1f}", f"{node:.2f}", f"{100 * node:.0f}",
                      f"{100 * node:.1f}", f"{node / 60:.1f}"}:
                out.setdefault(t, set()).add(f)

    for f in files:
        if not f.startswith(("results/", "docs/", "agents/")):
            continue
        try:
            walk(json.loads((ROOT / f).read_text()), f)
        except (OSError, json.JSONDecodeError):
            continue
    return out


def claims() -> list[dict]:
    """One row per result-like number on the checked pages: the claim, where, its file, whether it matches."""
    values = _committed_values()
    rows = []
    for page in pages():
        rel = str(page.relative_to(ROOT))
        text = page.read_text()
        for m, line in spans(page):
            try:
                ok = render(m["spec"]) == m["text"]
            except (ValueError, KeyError, json.JSONDecodeError):
                ok = False
            rows.append({"claim": m["text"], "where": f"{rel}:{line}", "file": m["spec"].split()[0],
                         "match": "yes" if ok else "NO (differs)"})
        for claim, line in unsourced(text):
            nums = re.findall(r"\d+(?:\.\d+)?", claim)
            holders = set.intersection(*(values.get(n, set()) for n in nums)) if nums else set()
            rows.append({"claim": claim, "where": f"{rel}:{line}",
                         "file": sorted(holders)[0] + (f" (+{len(holders) - 1})" if len(holders) > 1 else "")
                         if holders else "—", "match": "a value some file holds (not linked)" if holders
                         else "no committed source"})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", action="store_true")
    g.add_argument("--write", action="store_true")
    g.add_argument("--claims", action="store_true")
    p.add_argument("--json", type=Path, default=None, help="with --claims: also write the table as JSON")
    a = p.parse_args(argv)
    if a.check:
        problems = check()
        for line in problems:
            print(line)
        print(f"{len(problems)} problem(s) in {len(pages())} pages" if problems else
              f"every span matches its file; {', '.join(SOURCED)} quote numbers only from files")
        return 1 if problems else 0
    if a.write:
        try:
            print(f"{write()} page(s) rewritten")
        except (ValueError, KeyError, json.JSONDecodeError) as err:
            sys.exit(f"doc_numbers: {err}")
        return 0
    rows = claims()
    from uniada_sim import tables  # here: the module itself imports no package code at its top

    print("\n".join(tables.markdown(["claim", "where", "file", "match"],
                                    [[r['claim'], r['where'], r['file'], r['match']] for r in rows])))
    tally: dict[str, int] = {}
    for r in rows:
        tally[r["match"]] = tally.get(r["match"], 0) + 1
    print("\n" + "; ".join(f"{v} {k}" for k, v in tally.items()))
    if a.json:
        from uniada_sim.provenance import write_result

        write_result(a.json, {"claims": rows, "tally": tally},
                     command="python scripts/doc_numbers.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(main())
