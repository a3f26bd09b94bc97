"""Read an .rrd back with rerun's own reader, for the tests that check what a run logged."""
from __future__ import annotations

from pathlib import Path


def read_scalars(path: str | Path, entity: str, timeline: str = "step") -> dict[int, float]:
    """{time: value} of a Scalars entity in an .rrd."""
    from rerun.chunk import RrdReader

    out: dict[int, float] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path.lstrip("/") != entity.lstrip("/"):
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        col = next((n for n in names if n.endswith("scalars")), None)
        if col is None or timeline not in names:  # a static style chunk (SeriesLines)
            continue
        for t, v in zip(rb.column(names.index(timeline)).to_pylist(), rb.column(names.index(col)).to_pylist()):
            out[int(t)] = float(v[0])
    return out


def entities(path: str | Path) -> set[str]:
    """The entity paths an .rrd holds (without the leading /)."""
    from rerun.chunk import RrdReader

    return {c.entity_path.lstrip("/") for c in RrdReader(str(path)).stream().to_chunks()}
