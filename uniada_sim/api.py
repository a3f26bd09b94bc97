"""The Python API: ``drive``, ``compare``, ``attack``, ``offline``, ``sweep`` and ``bench`` as functions that return a
:class:`Result` (rows as a pandas DataFrame, the summary, the files written) instead of printing.

The command line calls these same functions with ``verbose=True``. With the default ``verbose=False``
what a command would print is kept in :attr:`Result.log`; progress bars still go to stderr. Bad input
raises :class:`~uniada_sim.errors.UserError` in one line; the values both take are checked by one layer
(:mod:`uniada_sim.inputs`), so the API refuses what the command line refuses, with the same expectation.

>>> from uniada_sim import api
>>> api.drive("highway-pilotnet", conditions=["clean"], episodes=0)
Traceback (most recent call last):
...
uniada_sim.inputs.InputError: episodes = 0: expected a whole number from 1 to 100000

A notebook-style walk through, run by the tests: ``docs/api.md``.
"""
from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

from uniada_sim.attacks.settings import AttackSettings
from uniada_sim import inputs
from uniada_sim.attacks import ATTACKS
from uniada_sim.errors import UserError
from uniada_sim.evaluation.seeds import EVAL_SEED
from uniada_sim.commands import sweep as sw
from uniada_sim.commands.attack import attack as run_attack
from uniada_sim.commands.compare import compare as run_compare
from uniada_sim.commands.conditions import compare_conditions
from uniada_sim.commands.drive import drive as run_drive
from uniada_sim.commands.offline import offline as run_offline
from uniada_sim.bench.protocol import PROTOCOLS, Protocol, protocol_named
from uniada_sim.bench.run import bench as run_bench
from uniada_sim.evaluation.closed_loop import Trial
from uniada_sim.evaluation.episode_metrics import KINDS as METRIC_KINDS
from uniada_sim.evaluation.offline import bind_clips, dataset_clips, recording_clips
from uniada_sim.sim.config import load_scenario
from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.victims import Victim, load_victim
from uniada_sim.workers import Pool


@dataclass
class Result:
    """What a command produced.

    ``rows``: one row per episode (drive, compare), per run (offline) or per cell (sweep), as a
    ``pandas.DataFrame``; ``summary``: per condition the metrics of
    :func:`uniada_sim.evaluation.summary.summarise` (drive, compare), the breaking eps and
    correlation (sweep), the artifact's metrics (attack), or ``{}`` (offline: its tables are the report
    in its folder); ``out``: the folder or file written (the default folder too, when the command chose
    it); ``log``: the text the command line prints."""
    rows: Any
    summary: dict
    out: Path | None = None
    log: str = ""
    extra: dict = field(default_factory=dict)


def _run(verbose: bool, fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` and the text it printed (printed as well when ``verbose``)."""
    if verbose:
        return fn(*args, **kwargs), ""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        out = fn(*args, **kwargs)
    return out, buf.getvalue()


def _frame(rows: list[dict]):
    import pandas as pd

    return pd.DataFrame([{k: v for k, v in r.items() if k != "key"} for r in rows])


def _artifacts(n) -> int:
    """Artifacts per universal cell: 1-9 (each needs its own generation clip; the CLI takes the same)."""
    return inputs.checked(inputs.ARTIFACTS, n, "artifacts")


_UNSET = object()


def _common(episodes=_UNSET, seed=_UNSET, eps=_UNSET, workers=_UNSET, scenario=_UNSET, **counts):
    """The values every command shares, checked as the command line checks them (None is no number)."""
    if episodes is not _UNSET:
        inputs.checked(inputs.COUNT, episodes, "episodes")
    if seed is not _UNSET:
        inputs.checked(inputs.SEED, seed, "seed")
    if eps is not _UNSET:
        inputs.checked(inputs.LEVELS, eps, "eps")
    if workers is not _UNSET:
        inputs.checked(inputs.COUNT, workers, "workers")
    if scenario is not _UNSET:
        inputs.path_like(scenario, "scenario", optional=True)
    for name, v in counts.items():
        inputs.checked(inputs.COUNT, v, name)


def _directions(directions):
    """An attack goal: None (the default) or {objective: +1 | -1}."""
    if directions is None:
        return None
    if not isinstance(directions, dict):
        raise UserError(f"directions = {directions!r}: expected a dict such as {{'steer': -1, 'acc': 1}}")
    for k, v in directions.items():
        if isinstance(v, bool) or v not in (1, -1):
            raise UserError(f"directions[{k!r}] = {v!r}: expected +1 or -1")
    return directions


def _pool(backend: str, workers: int) -> Pool:
    try:
        return Pool(backend, workers)
    except ValueError as err:
        raise UserError(str(err)) from None


def _metrics(names) -> tuple[str, ...]:
    """The closed-loop metrics asked for, each once, each a name of the registry."""
    names = tuple(dict.fromkeys(names))
    bad = [n for n in names if n not in METRIC_KINDS]
    if bad:
        raise UserError(f"metric {bad[0]!r}: expected one of {', '.join(sorted(METRIC_KINDS))}")
    return names


def _load(victim, name: str = "victim") -> Victim:
    """A Victim from a spec (str or path) or a loaded Victim; anything else refused in one line."""
    if isinstance(victim, Victim):
        return victim
    if not isinstance(victim, (str, os.PathLike)) or not str(victim).strip():
        shown = repr(victim).splitlines()[0][:60]
        raise UserError(f"{name} = {shown}: expected a victim spec (a shipped agent's name, a folder, KIND:...) "
                        "or a uniada_sim.victims.Victim")
    return load_victim(str(victim))


def _victim(victim, scenario: str | None = None):
    """(Victim, scenario) from a spec or a loaded victim; the scenario defaults to the victim's own. A victim
    that runs offline only is refused for the closed loop, as on the command line."""

    v = _load(victim)
    if hasattr(v.model, "bind_clips"):
        raise UserError(f"victim {v.name!r}: its inputs are computed from a whole recorded clip (optical flow), so "
                        "it runs offline only (api.offline)")
    inputs.path_like(scenario, "scenario", optional=True)
    scenario = scenario or v.scenario
    if scenario is None:
        raise UserError(f"victim {v.name!r} names no scenario of its own; pass scenario=")
    cam = load_scenario(scenario)["camera"]
    v.check_frames((cam["height"], cam["width"], 3), f"scenario {scenario!r}")
    return v, scenario


def drive(victim="highway-pilotnet", scenario: str | None = None, conditions: Sequence[str] = ("expert", "clean", "noise"),
          episodes: int = 50, seed: int = EVAL_SEED, noise_eps: float = 8.0, workers: int = 1,
          backend: str = "process", record: str | Path | None = None, json_path: str | Path | None = None,
          card: bool = False, overwrite: bool = False, verbose: bool = False, metrics: Sequence[str] = ()) -> Result:
    """The victim (a spec or a :class:`~uniada_sim.victims.Victim`) clean, under uniform noise of
    ±``noise_eps`` pixel levels and the expert, on seeds ``seed .. seed + episodes - 1``; optionally the
    clean episodes to a ``record`` .h5, the summary to ``json_path``, the model card (``card``); ``metrics``:
    closed-loop metrics each row adds (:data:`~uniada_sim.evaluation.episode_metrics.KINDS`)."""

    _common(episodes=episodes, seed=seed, workers=workers, scenario=scenario)
    inputs.checked(inputs.LEVELS, noise_eps, "noise_eps")
    conditions = inputs.names(conditions, "conditions")
    metrics = inputs.names(metrics, "metrics") if metrics else ()
    for name, value in (("record", record), ("json_path", json_path)):
        inputs.path_like(value, name, optional=True)
    v, scenario = _victim(victim, scenario)
    (summary, rows), log = _run(verbose, run_drive, v, scenario, tuple(conditions), episodes, seed, noise_eps,
                                pool=_pool(backend, workers), record=Path(record) if record else None,
                                overwrite=overwrite, json_path=Path(json_path) if json_path else None, card=card,
                                metrics=_metrics(metrics))
    return Result(_frame(rows), summary, Path(record) if record else None, log)


def compare(victim="highway-pilotnet", scenario: str | None = None, conditions: Sequence[str] = ("uniada", "noise"),
            eps: float = 2.0, episodes: int = 20, seed: int = EVAL_SEED, perturbations: Sequence[str | Path] = (),
            out: str | Path | None = None, workers: int = 1, backend: str = "process", directions: dict | None = None,
            allow_transfer: bool = False, overwrite: bool = False, video: str | Path | None = None,
            verbose: bool = False, artifacts: int = 1, metrics: Sequence[str] = (), _conditions=None) -> Result:
    """Paired clean / attacked episodes: ``conditions`` as on the command line (universal attacks are
    generated on the spot when no shipped artifact fits; ``fgsm-online``, ``noise``, ...), plus each
    artifact in ``perturbations``. ``out``: the report folder (default: keyed on every setting);
    ``video``: an MP4 written beforehand that the report links; ``artifacts`` N > 1: each universal method as N
    artifacts made from disjoint clips, with the spread of their failures in the report; ``metrics``: closed-loop
    metrics each row adds (:data:`~uniada_sim.evaluation.episode_metrics.KINDS`)."""

    _common(episodes=episodes, seed=seed, eps=eps, workers=workers, scenario=scenario)
    conditions = inputs.names(conditions, "conditions") if conditions or not perturbations else []
    if isinstance(perturbations, (str, bytes)):  # one path where a list goes: named, not split into letters
        raise UserError(f"perturbations = {perturbations!r}: expected a list of paths, e.g. [{perturbations!r}]")
    perturbations = [inputs.path_like(p, f"perturbations[{i}]") for i, p in enumerate(perturbations)]
    directions = _directions(directions)
    inputs.checked(inputs.COMPARE_ARTIFACTS, artifacts, "artifacts")
    metrics = inputs.names(metrics, "metrics") if metrics else ()
    for name, value in (("out", out), ("video", video)):
        inputs.path_like(value, name, optional=True)
    v, scenario = _victim(victim, scenario)
    if _conditions is None:  # the command line passes the conditions it has built and checked itself
        _conditions, log0 = _run(verbose, compare_conditions, v, scenario, list(map(Path, perturbations)),
                                 list(conditions), AttackSettings(eps, directions=directions),
                                 allow_transfer=allow_transfer, seed=seed, episodes=episodes,
                                 artifacts=artifacts, pool=_pool(backend, workers))
    else:
        log0 = ""
    trial = Trial(v, scenario, _conditions, episodes, seed, directions, allow_transfer, _metrics(metrics))
    (summary, folder, rows), log = _run(verbose, run_compare, trial, out_dir=Path(out) if out else None,
                                        pool=_pool(backend, workers), eps=eps, video=Path(video) if video else None,
                                        overwrite=overwrite)
    return Result(_frame(rows), summary, folder, log0 + log,
                  {"report": folder / "report.md", "conditions": _conditions})


def attack(victim, recording: str | Path, out: str | Path, method: str = "uniada", eps: float = 2.0, seed: int = 0,
           clip_len: int = 60, params: dict | None = None, overwrite: bool = False, verbose: bool = False) -> Result:
    """One perturbation from the first ``clip_len`` frames of a recording's first episode, saved to ``out``
    (an existing file is refused unless ``overwrite``)."""

    _common(seed=seed, eps=eps, clip_len=clip_len)
    inputs.names([method], "method", set(ATTACKS))
    if ATTACKS[method].closed_loop:
        raise UserError(f"method = {method!r}: it drives the victim between rounds, so it is generated by compare / "
                        f"sweep (conditions=[{method!r}]), not from a recording")
    inputs.path_like(recording, "recording")
    inputs.path_like(out, "out")
    inputs.mapping(params, "params")
    if Path(out).exists() and not overwrite:
        raise UserError(f"attack: out={str(out)!r}: exists; overwrite=True replaces it")
    v = _load(victim)
    try:
        clip = bind_clips(v.model, recording_clips(recording, 1, clip_len))[0]
        v.check_frames(clip.frames.shape[1:], str(recording))
    except ValueError as err:
        raise UserError(str(err)) from None
    result, log = _run(verbose, run_attack, v, clip, method,
                       AttackSettings(eps, params={method: params} if params else {}, seed=seed), Path(out))
    pert = load_perturbation(out)
    return Result(None, pert.metadata.get("metrics", {}), Path(out), log, {"tau": result.tau, "result": result})


def offline(victim, recording: str | Path | None = None, dataset: Sequence[str] = (), methods: Sequence[str] = ("uniada",),
            eps: float = 2.0, runs: int = 5, clips: int = 1, clip_len: int = 60, out: str | Path | None = None,
            seed: int = 0, overwrite: bool = False, verbose: bool = False) -> Result:
    """ME / SR tables of ``methods`` on clips of a recording or of dataset specs (``carla100:PATH``, ...)."""
    _common(seed=seed, eps=eps, runs=runs, clips=clips, clip_len=clip_len)
    methods = inputs.names(methods, "methods", set(ATTACKS))
    dataset = inputs.names(dataset, "dataset") if dataset else ()
    inputs.path_like(recording, "recording", optional=True)
    inputs.path_like(out, "out", optional=True)
    v = _load(victim)
    if bool(recording) == bool(dataset):
        raise UserError("offline: give exactly one of recording= and dataset=")
    try:
        found = dataset_clips(list(dataset), clip_len) if dataset else recording_clips(recording, clips, clip_len)
    except ValueError as err:
        raise UserError(str(err)) from None
    found = bind_clips(v.model, found)
    try:
        for c in found:  # a victim of other frames: refused naming the clip's file, before any attack runs
            v.check_frames(c.frames.shape[1:], c.source)
    except ValueError as err:
        raise UserError(str(err)) from None
    (rows, folder), log = _run(verbose, run_offline, v, found, list(methods), AttackSettings(eps, seed=seed), runs,
                               out_dir=Path(out) if out else None, overwrite=overwrite)
    return Result(_frame(rows), {}, folder, log)


def sweep(victims: Sequence[str] = ("highway-pilotnet",), conditions: Sequence[str] = ("uniada", "fgsm-online", "noise"),
          eps: Sequence[float] = (2, 4, 8), episodes: int = 10, seed: int = EVAL_SEED, out: str | Path | None = None,
          workers: int = 1, backend: str = "process", overwrite: bool = False, verbose: bool = False,
          artifacts: int = 3) -> Result:
    """The frontier: failure rate against eps for victims x conditions, the offline ME beside it; each
    universal cell over ``artifacts`` perturbations made from disjoint clips (uniada-cl: one)."""

    _common(episodes=episodes, seed=seed, workers=workers)
    _artifacts(artifacts)
    inputs.path_like(out, "out", optional=True)
    eps = inputs.checked_list(inputs.LEVELS, eps, "eps")
    conditions = inputs.names(conditions, "conditions")
    sw.grid(",".join(map(str, inputs.names(victims, "victims"))), ",".join(conditions), None, episodes)  # the CLI's checks
    vs = [_victim(v)[0] for v in inputs.names(victims, "victims")]
    grid = sw.Grid(vs, list(conditions), [float(e) for e in eps], episodes, seed, artifacts=artifacts)
    res, log = _run(verbose, sw.sweep, grid, out_dir=Path(out) if out else None, pool=_pool(backend, workers),
                    overwrite=overwrite)
    return Result(_frame(res["cells"]), {k: v for k, v in res.items() if k != "cells"}, res.get("out"), log)


def bench(victim="highway-pilotnet", scenario: str | None = None, surrogate: str | None = None, episodes: int = 20,
          out: str | Path | None = None, workers: int = 1, backend: str = "process", publish: bool = False,
          overwrite: bool = False, verbose: bool = False, protocol="standard-v2", artifacts: int = 3) -> Result:
    """A robustness protocol (:mod:`uniada_sim.bench`) on one victim: ``summary`` is
    the robustness card, ``rows`` one row per (eps, attack) plus the worst case, ``out`` the card's
    folder. ``protocol``: a registered protocol's label (:data:`~uniada_sim.bench.protocol.PROTOCOLS`,
    run at ``episodes`` and ``artifacts``), or a :class:`~uniada_sim.bench.protocol.Protocol` used as it
    is; the card says when it is not a registered protocol, or not at its size (20 episodes, 3 artifacts)."""

    _common(episodes=episodes, workers=workers, scenario=scenario)
    _artifacts(artifacts)
    inputs.path_like(out, "out", optional=True)
    if surrogate is not None:
        _load(surrogate, "surrogate")
    if isinstance(protocol, Protocol):
        if artifacts != 3:
            raise UserError(f"artifacts = {artifacts!r} with a protocol: set the protocol's own artifacts field instead")
    elif isinstance(protocol, str):
        protocol = replace(protocol_named(protocol), episodes=episodes, artifacts=artifacts)
    else:
        raise UserError(f"protocol = {protocol!r}: expected one of {', '.join(PROTOCOLS)} or a Protocol")
    v, scenario = _victim(victim, scenario)
    if surrogate is not None:
        _victim(surrogate, scenario)
    (card, folder), log = _run(verbose, run_bench, v, scenario, surrogate, protocol, out_dir=Path(out) if out else None,
                               pool=_pool(backend, workers), publish=publish, overwrite=overwrite)
    cells = [{"eps": float(e), "attack": name, **{k: a[k] for k in ("failures", "episodes", "rate", "kind", "stalls")}}
             for e, cell in card["eps"].items() for name, a in cell["attacks"].items()]
    cells += [{"eps": float(e), "attack": "worst case", **{k: cell["worst_case"][k] for k in ("failures", "episodes", "rate")},
               "kind": "ensemble", "stalls": None} for e, cell in card["eps"].items()]
    return Result(_frame(cells), card, folder, log, {"card": folder / "bench.md"})


__all__ = ["Result", "attack", "bench", "compare", "drive", "offline", "sweep"]
