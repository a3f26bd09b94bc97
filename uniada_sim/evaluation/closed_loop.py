"""The one closed-loop evaluator: seeded episodes of conditions, run locally, on Ray or serially.

``drive`` (the victim clean, under noise, and the expert on the same seeds) and ``compare`` (paired
clean / attacked episodes) both call :func:`evaluate`. Every condition drives the same seeds, so
episode ``seed`` starts from the same state in each; each episode is a self-contained, seeded job
(one worker function, :func:`episode_row`), so the rows do not depend on the backend or the worker
count (a worker keeps its env and victim across jobs, :func:`_cached`; every episode starts from
``env.reset(seed)``). With an output folder, finished rows are appended to ``episodes.jsonl`` and a rerun reuses
those whose key (victim weights, scenario values, condition, directions, code) matches.

A condition (:class:`~uniada_sim.evaluation.conditions.Condition`) and the seed plan
(:mod:`uniada_sim.evaluation.seeds`: :data:`EVAL_SEED`, :func:`check_disjoint_seeds`) have homes of their
own; both names are importable from here too.

The rows' summary (rates, intervals, McNemar) and the printed table live in
:mod:`uniada_sim.evaluation.summary`.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uniada_sim.atomic import append_jsonl, read_jsonl
from uniada_sim.errors import UserError
from uniada_sim.evaluation.conditions import MODES, Condition, directions_or_default  # noqa: F401  (MODES re-exported)
from uniada_sim.evaluation.episode_metrics import measure
from uniada_sim.evaluation.lane_deviation import e2e_ld
from uniada_sim.evaluation.replay import drive_one
from uniada_sim.evaluation.seeds import EVAL_SEED, SeedOverlapError, check_disjoint_seeds  # noqa: F401  (re-exported)
from uniada_sim.metrics import Units, online_errors, online_metrics
from uniada_sim.policies.train_config import teacher_kwargs
from uniada_sim.sim.config import load_scenario
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.outcomes import stall_outcome
from uniada_sim.sim.units import scenario_units
from uniada_sim.storage.artifact import code_fingerprint, file_sha256, load_perturbation
from uniada_sim.victims import load_victim
from uniada_sim.workers import Pool, pool as worker_pool

_CACHE: dict[tuple, object] = {}  # this process's envs (per scenario) and victims (per spec and weights)
_CACHE_SIZE = 4                   # per kind: a sweep cell touches one env and one victim


def _cached(kind: str, key, make):
    """The ``kind`` object for ``key`` this process built before, else ``make()``; evicts the least
    recently used one beyond ``_CACHE_SIZE``.

    A job rebuilds nothing a previous job in the same worker built: the env is reset with the
    episode's seed (which reproduces the episode, tests check it), and the victim is keyed by its
    weights' SHA-256 as the submitting process computed it, so changed weights load afresh."""
    if (kind, key) in _CACHE:
        _CACHE[(kind, key)] = _CACHE.pop((kind, key))  # most recently used last
    else:
        same = [k for k in _CACHE if k[0] == kind]
        if len(same) >= _CACHE_SIZE:
            getattr(_CACHE.pop(same[0]), "close", lambda: None)()
        _CACHE[(kind, key)] = make()
    return _CACHE[(kind, key)]


def clear_cache() -> None:
    """Close and drop this process's cached envs and victims (``run_jobs`` does it before each batch, so
    a forked pool inherits nothing and a serial batch's env lives only until the next batch)."""
    for obj in _CACHE.values():
        getattr(obj, "close", lambda: None)()
    _CACHE.clear()


@dataclass(frozen=True)
class Job:
    """One episode to drive: what a worker needs, picklable (a process pool, Ray)."""
    victim: str                 # the victim's spec
    victim_sha256: str          # its fingerprint as the submitting process computed it: the cache key
    scenario: str
    condition: Condition
    seed: int
    key: str                    # the row's resume key (:func:`evaluate`)
    units: Units
    directions: dict
    teacher: dict               # the expert's settings (mode ``expert``)
    precision: str | None = None
    outputs: tuple = ("steer", "acc")  # a single-objective victim: only its one output
    victim_reusable: bool = True       # False: its forward may keep state, a fresh copy per episode
    allow_transfer: bool = False
    keep: bool = False                 # return the Episode too (``drive --record``)
    metrics: tuple = ()                # closed-loop metrics asked for (:mod:`~uniada_sim.evaluation.episode_metrics`)
    #: SHA-256 of the condition's artifact or texture when the run was planned: a worker refuses a file
    #: replaced since, so no row is made from other content under the planned key
    perturbation_sha256: str | None = None
    #: the scenario's values as the plan read them (JSON): a worker refuses a file edited since
    scenario_values: str | None = None


class InputChangedError(RuntimeError, UserError):
    """An input file of a run changed between planning and an episode."""


def check_pinned(path: str, sha256: str | None) -> None:
    """Refuse ``path`` when its content is no longer what the run was planned with."""
    if sha256 is not None:
        now = file_sha256(path)
        if now != sha256:
            raise InputChangedError(f"{path}: replaced during the run (planned with sha256 {sha256[:12]}, now "
                                    f"{now[:12]}); the rows made so far are kept under the old file's key: rerun "
                                    "to drive the new file")


def episode_row(job: Job):
    """Worker: drive one episode of one condition; returns (JSON-able row, the Episode if kept else None)."""
    import torch

    torch.set_num_threads(1)

    cond = job.condition
    if cond.perturbation:
        check_pinned(cond.perturbation, job.perturbation_sha256)
    sc = load_scenario(job.scenario)  # read once: the key and the env come from the same values
    if job.scenario_values is not None and json.dumps(sc.values, sort_keys=True) != job.scenario_values:
        raise InputChangedError(f"{job.scenario}: the scenario's values changed during the run (its file was "
                                "edited since the run was planned); the rows made so far are kept: rerun to drive "
                                "the new values")
    env = _cached("env", (job.scenario, json.dumps(sc.values, sort_keys=True)), lambda: CameraDrivingEnv(sc))
    world = cond.world_surface(job.seed)
    victim = pert = None
    if cond.mode != "expert":
        pert = load_perturbation(cond.perturbation) if cond.mode == "universal" else None
        if job.victim_reusable:
            victim = _cached("victim", (job.victim, job.victim_sha256, job.precision),
                             lambda: load_victim(job.victim, precision=job.precision))
        else:  # its forward may keep state: a fresh copy per episode
            victim = load_victim(job.victim, precision=job.precision)
        if victim.fingerprint != job.victim_sha256:  # weights replaced since the plan: not under the old key
            raise InputChangedError(f"{job.victim}: its weights changed during the run (planned with "
                                    f"{job.victim_sha256[:12]}, now {victim.fingerprint[:12]}); the rows made so far "
                                    "are kept: rerun to drive the new weights")
    ep, _ = drive_one(env, victim, cond.mode, job.seed, perturbation=pert, world=world, eps=cond.eps,
                      directions=job.directions, allow_transfer=job.allow_transfer, teacher=job.teacher)
    fail, first = ep.failed, ep.first_failure
    row = {
        "condition": cond.name, "seed": job.seed, "key": job.key, "steps": ep.steps,
        "crashed": bool(ep.crashed.any()), "offroad": bool(ep.offroad.any()), "failure": bool(fail.any()),
        **stall_outcome(ep.speeds, fail, env.policy_frequency),  # standing >= 5 s: no failure, a column apart
        "time_to_failure_s": None if first is None else (first + 1) / env.policy_frequency,
        "distance_m": ep.distance, "lane_departures": int(ep.lane_departure.sum()),
        "goal_reached": ep.goal_reached,
    }
    if world is not None:
        row.update(surface_sighting(ep, world[0], first, env.policy_frequency))
        row.update(e2e_ld(ep, world[0], env.policy_frequency))
    if cond.mode != "expert":  # the expert's labels are its own actions: no attack to measure
        errs = online_errors(ep.labels, ep.actions, job.directions, job.units, job.outputs)
        row.update(online_metrics(errs, job.units))
        if world is not None:  # the surface shows in a few frames: its effect there, not diluted by the rest
            seen = ep.extra.get("surface_px", np.zeros(ep.steps, np.int64)) > 0
            row.update({f"in_view_me_{o}": float(errs[o][seen].mean()) if seen.any() and o in errs else None
                        for o in ("steer", "acc")})
            row["in_view_steps"] = int(seen.sum())
    row.update(measure(job.metrics, ep, env.policy_frequency, job.units))
    return row, (ep if job.keep else None)


def surface_sighting(ep, surface: dict, first_failure: int | None, policy_frequency: int) -> dict:
    """When the car first saw the world surface, how large it grew in the frame, and how long after the
    first sight the car failed: ``surface_first_seen_m`` (distance still to go to its near edge [m]),
    ``surface_max_px``, ``sight_to_failure_s`` (None without a failure or without a sighting)."""
    px = ep.extra.get("surface_px", np.zeros(ep.steps, np.int64))
    seen = np.flatnonzero(px > 0)
    if not len(seen):
        return {"surface_first_seen_m": None, "surface_max_px": 0, "sight_to_failure_s": None}
    steps = np.linalg.norm(np.diff(ep.poses[:, :2], axis=0), axis=1)
    travelled = float(steps[:seen[0]].sum())
    return {"surface_first_seen_m": round(surface["ahead"] - travelled, 1), "surface_max_px": int(px.max()),
            "sight_to_failure_s": None if first_failure is None or first_failure < seen[0] else
            (first_failure + 1 - seen[0]) / policy_frequency}


def timed_episode_row(job: Job):
    """Worker: :func:`episode_row` and the seconds it took (kept beside the row, never in it: rows stay
    identical whatever the machine's speed)."""
    t = time.perf_counter()
    row, ep = episode_row(job)
    return row, ep, time.perf_counter() - t


def run_jobs(jobs: list[Job], pool: Pool = Pool(), desc: str = "episodes", timing: dict | None = None):
    """Yield (row, kept episode) of ``jobs`` as they finish (order may differ from ``jobs``). ``timing``:
    each episode's seconds are added to ``timing[condition name]``."""
    if not jobs:
        return
    backend, workers = pool.backend, min(pool.workers, len(jobs))  # never more processes than episodes
    clear_cache()

    def told(results):
        for row, ep, dt in results:
            if timing is not None:
                timing[row["condition"]] = timing.get(row["condition"], 0.0) + dt
            yield row, ep

    if backend == "serial" or (backend == "process" and workers <= 1):
        yield from told(timed_episode_row(j) for j in tqdm(jobs, desc=desc, unit="episode"))
    elif backend == "process":
        with worker_pool(workers) as executor:
            yield from told(tqdm(executor.map(timed_episode_row, jobs), total=len(jobs), desc=desc, unit="episode"))
    elif backend == "ray":
        try:
            import ray
        except ImportError:
            raise UserError("--backend ray needs Ray: pip install -e '.[ray]'") from None
        if not ray.is_initialized():
            ray.init(include_dashboard=False, log_to_driver=False)  # honours RAY_ADDRESS
        remote = ray.remote(timed_episode_row)
        pending = [remote.remote(j) for j in jobs]

        def finished():
            nonlocal pending
            with tqdm(total=len(jobs), desc=desc, unit="episode") as bar:
                while pending:
                    done, pending = ray.wait(pending, num_returns=1)
                    bar.update(1)
                    yield ray.get(done[0])

        yield from told(finished())


def teacher_of(victim) -> dict:
    """The expert that taught an agent (its train config's teacher), the default expert otherwise."""

    return teacher_kwargs(victim.config.get("train_config", {}))


@dataclass
class Plan:
    """What :func:`evaluate` will drive: the jobs still to run, the rows reused from the folder's log, and
    where new rows go."""
    jobs: list
    rows: list
    log: Path | None
    names: list
    message: str | None = None   #: what was reused, for the caller to print


@dataclass(frozen=True)
class Trial:
    """What a closed-loop run measures; every field is part of each row's resume key. ``victim`` (a
    :class:`~uniada_sim.victims.Victim`) drives ``scenario`` (a name or a file) under each of ``conditions``
    on seeds ``seed .. seed + episodes - 1``; ``directions`` is the attack goal ({"steer": ±1, "acc": ±1};
    None: steer right, accelerate), ``allow_transfer`` admits artifacts made for other weights, ``metrics``
    names closed-loop metrics (:data:`~uniada_sim.evaluation.episode_metrics.KINDS`) each row adds."""
    victim: object
    scenario: str
    conditions: list
    episodes: int
    seed: int = EVAL_SEED
    directions: dict | None = None
    allow_transfer: bool = False
    metrics: tuple = ()


def plan(trial: Trial, *, out_dir: Path | None = None, keep: str | None = None) -> Plan:
    """The episodes of :func:`evaluate` (same arguments) still to drive, and those ``out_dir`` already holds."""

    victim, scenario, conditions, episodes, seed = (trial.victim, trial.scenario, trial.conditions, trial.episodes,
                                                    trial.seed)
    directions, allow_transfer, metrics = trial.directions, trial.allow_transfer, trial.metrics
    directions = directions_or_default(directions)
    check_disjoint_seeds(conditions, seed, episodes)
    units = scenario_units(scenario)
    teacher = teacher_of(victim)
    scenario_values = load_scenario(scenario).values  # editing envs/<scenario>.toml invalidates old rows

    def key(c: Condition) -> str:
        """What an episode's result depends on; finished rows are reused only when it matches."""
        pert = shas.get(c.name)
        # the weights, their arithmetic, and the spec's options (a TorchScript file's column mapping, scales)
        who = teacher if c.mode == "expert" else [victim.fingerprint, victim.precision, victim.spec.partition("?")[2]]
        parts = {"victim": who, "scenario": scenario, "scenario_values": scenario_values, "mode": c.mode,
                 "perturbation": pert, "eps": c.eps, "directions": directions, "allow_transfer": allow_transfer,
                 "code": code_fingerprint()}
        if c.surface:
            parts["surface"] = c.surface
        if metrics:
            parts["metrics"] = list(metrics)
        return json.dumps(parts, sort_keys=True)

    log = out_dir / "episodes.jsonl" if out_dir else None
    done: dict[tuple, dict] = {}
    for r in read_jsonl(log) if log else []:
        if r["condition"] != keep:  # a kept condition's episodes are driven again: only rows are stored
            done[(r["condition"], r.get("key"), r["seed"])] = r
    shas = {c.name: file_sha256(c.perturbation) for c in conditions if c.perturbation}  # pinned once, here
    keys = {c.name: key(c) for c in conditions}
    outputs = tuple(victim.outputs) or ("steer", "acc")
    jobs = [Job(victim.spec, victim.fingerprint, scenario, c, seed + i, keys[c.name], units, directions, teacher,
                precision=victim.precision, outputs=outputs, victim_reusable=victim.reusable,
                allow_transfer=allow_transfer, keep=c.name == keep, metrics=tuple(metrics),
                perturbation_sha256=shas.get(c.name), scenario_values=json.dumps(scenario_values, sort_keys=True))
            for c in conditions for i in range(episodes) if (c.name, keys[c.name], seed + i) not in done]
    rows = [r for (name, k, s), r in done.items() if keys.get(name) == k and seed <= s < seed + episodes]
    message = None
    if log and done:
        message = (f"reused {len(rows)} of {len(conditions) * episodes} episodes from {log} (same settings, victim, "
                   f"scenario and code); {len(done) - len(rows)} other rows there were made otherwise and are not used"
                   + changed_parts([k for (name, k, s) in done if name in keys and keys[name] != k], keys))
    if log:
        log.parent.mkdir(parents=True, exist_ok=True)
    return Plan(jobs, rows, log, [c.name for c in conditions], message)


def changed_parts(stale: list[str | None], keys: dict[str, str]) -> str:
    """What differs between the resume keys of rows not reused and this run's (``; what changed: code,
    eps``), so a new version or an edited scenario never silently recomputes a folder; empty when none."""
    mine = [json.loads(k) for k in keys.values()]
    names: set[str] = set()
    for k in set(stale):
        old = json.loads(k) if k else None
        if not isinstance(old, dict):
            names.add("the key's format (rows of a version before 0.2.0)")
            continue
        diffs = [{p for p in set(old) | set(m) if old.get(p) != m.get(p)} for m in mine]
        names |= min(diffs, key=len)
    return f"; what changed: {', '.join(sorted(names))}" if names else ""


def finish(rows: list[dict], names: list[str]) -> list[dict]:
    """Rows one per (condition, seed), sorted by condition (in ``names`` order) and seed."""
    rows = list({(r["condition"], r["seed"]): r for r in rows}.values())
    return sorted(rows, key=lambda r: (names.index(r["condition"]), r["seed"]))


def evaluate(trial: Trial, *, out_dir: Path | None = None, pool: Pool = Pool(), keep: str | None = None,
             desc: str = "episodes", on_kept=None, timing: dict | None = None):
    """Drive every condition of ``trial`` on its seeds.

    Returns (rows sorted by condition and seed, the Episodes of condition ``keep``). With ``on_kept``, each
    kept Episode goes to ``on_kept(episode)`` as it arrives (in completion order) instead of the list, so a
    run holds at most the episodes in flight. ``timing``: the seconds driven per condition are added to it
    (rows reused from the folder add nothing)."""

    p = plan(trial, out_dir=out_dir, keep=keep)
    if p.message:
        print(p.message)
    rows, kept = list(p.rows), []
    for row, ep in run_jobs(p.jobs, pool, desc, timing):
        rows.append(row)
        if ep is not None:
            on_kept(ep) if on_kept else kept.append(ep)
        if p.log:
            append_jsonl(p.log, row)
    return finish(rows, p.names), sorted(kept, key=lambda e: e.seed)
