"""A registry table read lazily: the objects its rows name, each module imported on first use.

>>> from typing import NamedTuple
>>> class Row(NamedTuple):
...     module: str
...     attr: str
>>> table = {"join": Row("os.path", "join")}
>>> Lazy(table, "attr")["join"]("a", "b"), list(Lazy(table, "attr"))
('a/b', ['join'])
"""
from __future__ import annotations

import importlib
from collections.abc import Mapping


class Lazy(Mapping):
    """name -> ``getattr(import_module(row.module), row.<field>)`` for the rows ``table`` holds now (a test that
    adds a row sees it at once)."""

    def __init__(self, table: dict, field: str):
        self.table, self.field = table, field

    def __getitem__(self, name: str):
        row = self.table[name]
        return getattr(importlib.import_module(row.module), getattr(row, self.field))

    def __iter__(self):
        return iter(self.table)

    def __len__(self) -> int:
        return len(self.table)
