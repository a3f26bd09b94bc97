"""Generations and episodes on one local pool: a generation waits only for the artifact it starts from,
an episode only for the artifact it injects, so both cores stay busy for the whole run.

Before, a bench made every universal artifact first (two waves, the second, uniada-cl's closed-loop
rounds, three generations on two workers) and drove afterwards: a core sat idle whenever fewer
generations than workers were left. Here every free worker takes the next task: a generation whose
start is made (the longest work, and what unlocks episodes), else an episode whose artifact exists
(clean, the expert and the per-frame attacks need none). Each task is the same self-contained
function as before (:func:`~uniada_sim.generation.generate.timed_make`,
:func:`~uniada_sim.evaluation.closed_loop.timed_episode_row`), so files and rows are identical to those
made one after another; only when they are made changes. The seconds each task took come back beside
its result and make the timing table (:func:`timing_table`): worker-seconds generating, driving, idle.
"""
from __future__ import annotations

import time
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tqdm import tqdm

from uniada_sim import tables
from uniada_sim.atomic import append_jsonl
from uniada_sim.errors import Interrupted
from uniada_sim.evaluation.closed_loop import Trial, clear_cache, finish, plan, timed_episode_row
from uniada_sim.evaluation.conditions import Condition, ConditionName
from uniada_sim.generation.generate import Generation, job_of, timed_make
from uniada_sim.workers import Pool, pool as worker_pool, stop


@dataclass
class Item:
    """One condition of the run: built by ``build(path)`` once its artifact ``needs`` is made (None: now)."""
    name: str
    needs: Generation | None
    build: Callable[[str | None], Condition]


def drive_with_generations(victim, scenario: str, items: list[Item], episodes: int, seed: int, *, out_dir,
                           pool: Pool, allow_transfer: bool = False, desc: str = "episodes", log=print):
    """Make the artifacts ``items`` need and drive every item's episodes, all on one pool of
    ``pool.workers`` local processes. Returns (rows as :func:`~uniada_sim.evaluation.closed_loop.evaluate`
    returns them, the conditions in ``items`` order, timing: ``wall_s``, ``workers``, ``generation_s``
    per artifact name, ``driving_s`` per condition, ``idle_s``)."""

    gens: dict[str, Generation] = {}          # key -> generation still to make
    made: dict[str, Path | None] = {}         # key -> its file once made or found
    start: dict[str, str | None] = {}         # key -> the key of the artifact it starts from
    for it in items:
        for g in filter(None, (it.needs, it.needs.start() if it.needs else None)):
            k = g.key()
            if k not in made:
                made[k] = g.find()
                s = g.start()
                start[k] = s.key() if s else None
                if made[k] is None:
                    gens[k] = g
    need = {it.name: it.needs.key() if it.needs else None for it in items}
    conds: dict[str, Condition] = {}
    rows, reused, total = [], 0, len(items) * episodes
    timing = {"workers": pool.workers, "generation_s": {}, "driving_s": {}}
    jobs: list = []

    def release():
        """Plan the episodes of every item whose artifact is made now."""
        nonlocal reused
        ready = [it for it in items if it.name not in conds and (need[it.name] is None or made[need[it.name]])]
        if not ready:
            return
        for it in ready:
            conds[it.name] = it.build(None if need[it.name] is None else str(made[need[it.name]]))
        p = plan(Trial(victim, scenario, [conds[it.name] for it in ready], episodes, seed, allow_transfer=allow_transfer), out_dir=out_dir)
        rows.extend(p.rows)
        reused += len(p.rows)
        jobs.extend(p.jobs)
        bar.total -= len(p.rows)   # the bar counts the episodes still to drive
        bar.refresh()

    bar = tqdm(total=total, desc=desc, unit="episode")
    release()
    log_path = out_dir / "episodes.jsonl" if out_dir else None
    if gens:
        log(f"generating {len(gens)} artifacts and driving side by side, {pool.workers} at a time")
    clear_cache()  # a forked worker inherits no env or victim
    t0 = time.perf_counter()
    executor = worker_pool(pool.workers)
    running: dict = {}                         # future -> ("gen", key, generation) | ("episode", None, None)
    try:
        while gens or jobs or running:
            while len(running) < pool.workers:
                ready = [k for k in gens if start[k] is None or made[start[k]]]
                if ready:
                    k = ready[0]
                    g = gens.pop(k)
                    running[executor.submit(timed_make, job_of(g))] = ("gen", k, g)
                elif jobs:
                    running[executor.submit(timed_episode_row, jobs.pop(0))] = ("episode", None, None)
                else:
                    break
            if not running:
                raise RuntimeError("scheduler: generations left whose start is never made: " + ", ".join(gens))
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                what, k, g = running.pop(fut)
                if what == "gen":
                    lines, dt = fut.result()
                    for line in lines:
                        log(line)
                    made[k] = g.find()
                    timing["generation_s"][made[k].name] = round(dt, 1)
                    release()
                else:
                    row, _, dt = fut.result()
                    rows.append(row)
                    if log_path:
                        append_jsonl(log_path, row)
                    timing["driving_s"][row["condition"]] = timing["driving_s"].get(row["condition"], 0.0) + dt
                    bar.update(1)
    except KeyboardInterrupt:  # workers ignore SIGINT: stop them now rather than wait out their work
        stop(executor)
        raise Interrupted(f"interrupted: {len(rows) - reused} episodes kept in {log_path} and the artifacts made "
                          "so far kept; run the command again to go on") from None
    except BaseException:
        executor.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        bar.close()
    executor.shutdown(wait=True)
    wall = time.perf_counter() - t0
    if log_path and reused:
        log(f"reused {reused} of {total} episodes from {log_path} (same settings, victim, scenario and code)")
    busy = sum(timing["generation_s"].values()) + sum(timing["driving_s"].values())
    timing["driving_s"] = {c: round(v, 1) for c, v in timing["driving_s"].items()}
    timing.update(wall_s=round(wall, 1), idle_s=round(max(pool.workers * wall - busy, 0.0), 1))
    names = [it.name for it in items]
    return finish(rows, names), [conds[n] for n in names], timing


def phase_timing(workers: int, generation_s: dict, driving: dict, phases: list[tuple[str, float]]) -> dict:
    """The timing record of a run made phase after phase: its phases' wall times, the seconds of each
    artifact made and of each condition driven, and the workers' idle time."""
    wall = sum(dt for _, dt in phases)
    busy = sum(generation_s.values()) + sum(driving.values())
    return {"workers": workers, "generation_s": dict(generation_s),
            "driving_s": {c: round(v, 1) for c, v in driving.items()}, "wall_s": round(wall, 1),
            "idle_s": round(max(workers * wall - busy, 0.0), 1),
            "phases": [{"phase": name, "wall_s": round(dt, 1)} for name, dt in phases]}


def timing_table(timing: dict) -> list[str]:
    """Markdown lines: the wall time per phase, where the workers' time went (generating, driving, idle),
    and per attack (summed over its eps and artifacts) the minutes generating and driving."""
    gen, drive = timing.get("generation_s", {}), timing.get("driving_s", {})
    w = timing.get("workers", 1)
    phases = timing.get("phases", [])
    lines = tables.markdown(["phase", "wall [min]"], [[ph['phase'], f"{ph['wall_s'] / 60:.1f}"] for ph in phases])
    cap = w * timing.get("wall_s", 0.0)
    if cap > 0:
        g, d, idle = sum(gen.values()), sum(drive.values()), timing.get("idle_s", 0.0)
        lines += ["", f"{w} worker{'s' if w > 1 else ''} x {timing['wall_s'] / 60:.1f} min = {cap / 60:.1f} worker-min: "
                  f"generating {len(gen)} artifact{'s' if len(gen) != 1 else ''} {g / 60:.1f} ({g / cap:.0%}), "
                  f"driving {d / 60:.1f} ({d / cap:.0%}), idle {idle / 60:.1f} ({idle / cap:.0%})."]
    per = timing.get("per_condition", {})
    if per:
        by: dict[str, list[float]] = {}
        for name, t in per.items():
            acc = by.setdefault(ConditionName.parse(name).method, [0.0, 0.0])
            acc[0] += t.get("generation_s") or 0.0
            acc[1] += t.get("driving_s") or 0.0
        lines += ["", *tables.markdown(["attack (all eps, all artifacts)", "generating [min]", "driving [min]"],
                                       [[name, f"{g / 60:.1f}", f"{d / 60:.1f}"] for name, (g, d) in by.items()])]
    return lines
