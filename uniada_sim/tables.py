"""The one Markdown-table writer: reports, cards, the leaderboard and the docs' generated tables all go
through :func:`markdown` (torch-free, no imports).

>>> print("\\n".join(markdown(["victim", "failures"], [["highway-pilotnet", "19/20"], ["highway-cilrs", "0/20"]])))
| victim | failures |
|---|---|
| highway-pilotnet | 19/20 |
| highway-cilrs | 0/20 |
"""
from __future__ import annotations


def row(cells) -> str:
    """One table row: ``| a | b |`` (each cell as ``str`` gives it)."""
    return "| " + " | ".join(map(str, cells)) + " |"


def markdown(header, rows=(), align: str = "") -> list[str]:
    """The lines of a table: the header row, the ``|---|`` rule, then one line per row of ``rows``. ``align``:
    one letter per column, ``r`` right-aligns it (``---:``); unnamed columns are left as Markdown's default.

    >>> markdown(["case", "peak [MiB]"], [["a", 39]], align="lr")[1]
    '|---|---:|'
    """
    header = list(header)
    rule = "|" + "".join("---:|" if a == "r" else "---|" for a in align.ljust(len(header), "l"))
    return [row(header), rule] + [row(r) for r in rows]
