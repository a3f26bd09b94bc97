"""Offline evaluation: attack recorded clips, report ME / SR like the paper, compare methods.

A clip is a run of consecutive frames of one recorded episode (default: the
first 60 frames of episodes 0, 1, 2, ...). Every method runs ``runs`` times
per clip with seeds ``seed + run``; UniAda vs UniEqual is compared by a
two-sample t-test over the runs (per clip, and on the per-run averages over
clips), as the paper does.
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from uniada_sim import tables
from uniada_sim.atomic import append_jsonl, read_jsonl, save_figure, write_csv, write_text
from uniada_sim.attacks import ATTACKS, get_attack, non_default
from uniada_sim.attacks.base import full_directions
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.metrics import Units, attack_metrics
from uniada_sim.storage.artifact import code_fingerprint, save_perturbation
from uniada_sim.storage.clip import Clip
from uniada_sim.storage.datasets import load_clip
from uniada_sim.storage.recording import Recording


def dataset_clips(specs: list[str], clip_len: int | None = None) -> list[Clip]:
    """Clips from dataset loaders (``carla100:PATH`` ...), decoded once; the command as a side input."""

    clips = []
    for spec in specs:
        dc = load_clip(spec)
        n = len(dc) if clip_len is None else min(len(dc), clip_len)
        command = dc.labels.get("command", np.full(len(dc), 2))[:n]
        note = dc.note or ("" if "speed_ms" in dc.labels else f"{dc.source}: no speed labels, 0 m/s is fed to the victim")
        clips.append(replace(dc, frames=dc.frames[:n], speeds=dc.speeds[:n], mask=None if dc.mask is None else dc.mask[:n],
                             note=note, side={"command": np.asarray(command, np.float32)},
                             labels={k: v[:n] for k, v in dc.labels.items()}, names=dc.names[:n]))
    return clips


def recording_clips(path: str | Path, n_clips: int = 1, clip_len: int = 60, first_episode: int = 0) -> list[Clip]:
    """Clips of ``clip_len`` frames from consecutive episodes of a recording (shorter episodes give all frames)."""

    clips = []
    with Recording(path) as rec:
        if len(rec) == 0:
            raise ValueError(f"{path}: the recording holds no episodes")
        if first_episode + n_clips > len(rec):
            raise ValueError(f"{path}: --clips {n_clips}: the recording holds {len(rec)} episode(s); ask for at most "
                             f"{len(rec) - first_episode}")
        for i in range(first_episode, min(len(rec), first_episode + n_clips)):
            ep = rec.episode(i)
            stop = min(len(ep), clip_len)
            if stop == 0:
                continue
            clips.append(Clip(f"ep{i:03d}[0:{stop}]", ep.frames[0:stop], ep.speeds[0:stop], f"{path}#episode{i}",
                              seeds=(int(ep.seed),)))
    if not clips:
        raise ValueError(f"{path}: no frames in episodes {first_episode}..{first_episode + n_clips - 1}")
    return clips


def bind_clips(model, clips: list[Clip]) -> list[Clip]:
    """Victims with per-frame side inputs computed from the clean clip (MotionTransformer's optical
    flow) build them once here; their clips get the frame index as an extra measurement column.
    Victims attacked in their own input domain (MotionTransformer's cropped 224x224 input) get
    their frames (and masks) in that domain."""
    if hasattr(model, "bind_clips"):
        metas = model.bind_clips([(c.frames, c.speeds) for c in clips])
        clips = [replace(c, side={**c.side, "frame_index": m[:, -1].copy()}) for c, m in zip(clips, metas)]
    if hasattr(model, "prepare_frames"):
        clips = [replace(c, frames=f, mask=m) for c in clips for f, m in [model.prepare_frames(c.frames, c.mask)]]
    return clips


def run_attack(model, clip: Clip, method: str, settings: AttackSettings, units: Units, progress: bool = False):
    """Generate one perturbation of ``method`` on a clip, made as ``settings`` say (eps, the method's preset and
    params, goal, seed, device), and measure it. Returns (AttackResult, metrics dict).

    The metrics cover steer and acc, plus throttle and brake for a victim that attacks them
    (CoIL's three-objective mode), each with the attack's direction."""
    attack = get_attack(method, model, preset=settings.preset(method), params=settings.params_of(method),
                        eps=settings.eps, seed=settings.seed, device=settings.device, directions=settings.directions)
    result = attack.generate(clip.frames, clip.measurements(model), mask=clip.mask, progress=progress)
    return result, measure(attack, clip, result.tau, settings.directions, units)


def measure(attack, clip: Clip, tau, directions, units: Units) -> dict:
    """ME / SR of ``tau`` on ``clip`` for the attack's model, per objective (steer, acc, and throttle /
    brake for a victim that attacks them), each in the attack's direction."""
    model = attack.model
    f, s = attack.prepare(clip.frames, clip.measurements(model))
    clean = attack.predict(f, s).cpu().numpy()
    adv = attack.predict(f, s, torch.as_tensor(tau, device=attack.device)).cpu().numpy()
    objs = ["steer", "acc"] + [o for o in ("throttle", "brake") if o in getattr(model, "attack_objectives", ())]
    objs = [o for o in objs if o in getattr(model, "outputs", objs) or o in ("throttle", "brake")]
    dirs = full_directions(directions)
    return attack_metrics(clean, adv, {o: dirs[o] for o in objs}, units)


def noop_flags(result, metrics: dict) -> list[str]:
    """What makes a result no measurement: a perturbation that rounds to zero on every pixel, or an
    ME of exactly 0. Empty when the result is a measurement."""
    flags = []
    if result.rounds_to_zero:
        flags.append(f"NO-OP: the quantised perturbation changes no pixel (max |tau| "
                     f"{result.stats['max_abs_tau']:.3g} levels)")
    attacked = result.params.get("objectives", list(metrics))
    flags += [f"ME_{o} is exactly 0" for o, m in metrics.items() if m["ME"] == 0.0 and o in attacked]
    return flags


def describe_result(result) -> str:
    """One line: max |tau| against eps and the fraction of pixel values the injection changes."""
    st = result.stats
    return (f"max |tau| {st['max_abs_tau']:.3f} levels = {st['max_abs_over_eps']:.2f} x eps; "
            f"{100 * st['survival']:.1f}% of pixel values survive uint8 quantisation")


def artifact_metadata(result, metrics: dict, clip: Clip, eps: float, seed: int, units: Units, victim: dict,
                      preset: str | None, directions: dict | None, **extra) -> dict:
    """The JSON metadata of a perturbation artifact (``attack``, ``offline`` and ``compare``)."""
    dirs = full_directions(directions)
    return {"method": result.method, "universal": result.universal, "eps": eps,
            "directions": {o: dirs[o] for o in result.params.get("objectives", ["steer", "acc"])},
            "preset": preset or "authors", "hyperparameters": result.params,
            "non_default": non_default(result.params, ATTACKS[result.method]),
            **victim, "clip": clip.name, "clip_source": clip.source, "frames": int(len(clip.frames)),
            "mask": "given" if clip.mask is not None else None, "seed": seed, "wall_time_s": result.wall_time_s,
            "generation_seeds": [int(x) for x in clip.seeds],
            "injection": result.stats, "flags": noop_flags(result, metrics), "metrics": metrics,
            "units": {"steer": "deg", "acc": units.acc_unit}, **extra}


def welch_t(a, b) -> float:
    """Two-sided p-value of a two-sample t-test (Welch); nan when undefined."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2 or (np.std(a) == 0 and np.std(b) == 0):
        return float("nan")
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def evaluate_offline(model, clips: list[Clip], methods: list[str], settings: AttackSettings, runs: int, units: Units,
                     *, out_dir: Path | None = None, victim: dict | None = None, log=print, warn=None):
    """All methods x clips x runs, made as ``settings`` say (run k seeded ``settings.seed + k``). With
    ``out_dir``, rows are appended to ``out_dir/rows.jsonl`` as they finish, and rows already there with the
    same settings are reused, so an interrupted evaluation resumes; each run's perturbation is saved to
    ``out_dir/artifacts`` (``<method>-<clip>-run<k>.npz``, the format of ``uniada-sim attack``). ``victim``:
    the record stored in each artifact. A run that is no measurement (see :func:`noop_flags`) is flagged in
    its row and reported through ``warn``."""

    eps, seed, directions = settings.eps, settings.seed, settings.directions
    results_path = Path(out_dir) / "rows.jsonl" if out_dir is not None else None
    artifact_dir = Path(out_dir) / "artifacts" if out_dir is not None else None
    warn = warn or (lambda msg: print(f"warning: {msg}", file=sys.stderr))
    done: dict[tuple, dict] = {}
    for r in read_jsonl(results_path) if results_path else []:
        done[r.get("key")] = r
    rows, reused = [], 0
    for method in methods:
        if method not in ATTACKS:
            raise ValueError(f"unknown method {method!r}; expected one of {sorted(ATTACKS)}")
        preset, params = settings.preset(method), settings.params_of(method)
        key_settings = json.dumps({"directions": full_directions(directions), "preset": preset,
                                   "params": params if params is not None else {}}, sort_keys=True, default=str)
        for clip in clips:
            for run in range(runs):
                # everything the row depends on: an edited setting, seed, victim or clip recomputes it
                key = hashlib.sha256(json.dumps([method, clip.name, clip.source, clip.content_sha256, run, seed + run,
                                                 eps, key_settings, victim or {}, code_fingerprint()],
                                                default=str).encode()).hexdigest()[:16]
                if key in done:
                    rows.append(done[key])
                    reused += 1
                    continue
                res, m = run_attack(model, clip, method, replace(settings, seed=seed + run), units)
                flags = noop_flags(res, m)
                row = {"method": method, "preset": preset or "authors", "clip": clip.name, "run": run,
                       "eps": eps, "seed": seed + run,
                       **{f"ME_{o}_{units.slug(o)}": v["ME"] for o, v in m.items()},
                       **{f"SR_{o}@{k}{units.slug(o)}": x for o, v in m.items() for k, x in v["SR"].items()},
                       "max_abs_over_eps": res.stats["max_abs_over_eps"], "survival": res.stats["survival"],
                       "flag": "; ".join(flags), "wall_time_s": res.wall_time_s, "settings": key_settings, "key": key}
                if artifact_dir is not None:
                    path = Path(artifact_dir) / f"{method}-{_safe(clip.name)}-eps{eps:g}-run{run}-{key[:8]}.npz"
                    save_perturbation(path, res.tau, artifact_metadata(
                        res, m, clip, eps, seed + run, units, victim or {}, preset, directions),
                        res.traces)
                    row["artifact"] = str(path)
                rows.append(row)
                log(f"{method:<14} {clip.name:<14} run {run}: ME steer {m['steer']['ME']:+.3f} deg, "
                    f"acc {m['acc']['ME']:+.3f} {units.acc_unit}; {describe_result(res)} ({res.wall_time_s:.1f} s)")
                for f in flags:
                    warn(f"{method} on {clip.name}, run {run}: {f}")
                if results_path:
                    append_jsonl(results_path, row)
    if done:
        log(f"reused {reused} of {len(rows)} runs from {results_path} (same settings, victim, clip and code)")
    return rows


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name).strip("_")


def summary_tables(rows: list[dict], units: Units) -> dict[str, str]:
    """Markdown tables: ME per clip and average, SR ladder averages, t-tests UniAda vs UniEqual.
    A cell holding a flagged run (no-op perturbation, ME exactly 0) is marked with ⚠."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    clips = list(dict.fromkeys(r["clip"] for r in rows))
    runs = sorted({r["run"] for r in rows})
    objs = [o for o in ("steer", "acc", "throttle", "brake") if f"ME_{o}_{units.slug(o)}" in rows[0]]
    col = {o: f"ME_{o}_{units.slug(o)}" for o in objs}

    def sel(method, clip=None):
        return [r for r in rows if r["method"] == method and (clip is None or r["clip"] == clip)]

    def get(method, clip, c):
        return [r[c] for r in sel(method, clip)]

    def per_run_avg(method, c):
        return [np.mean([r[c] for r in rows if r["method"] == method and r["run"] == k]) for k in runs]

    def mark(method, clip=None):
        return " ⚠" if any(r.get("flag") for r in sel(method, clip)) else ""

    me_rows = []
    for clip in clips + ["average"]:
        cells = []
        for m in methods:
            for o in objs:
                v = get(m, clip, col[o]) if clip != "average" else per_run_avg(m, col[o])
                cells.append(f"{np.mean(v):+.3f} ± {np.std(v):.3f}" + mark(m, None if clip == "average" else clip))
        me_rows.append([clip, *cells])
    me = tables.markdown(["clip", *(f"{m} ME_{o} ({units.unit(o)})" for m in methods for o in objs)], me_rows)
    inj = tables.markdown(["method", "max \\|tau\\| / eps", "pixel values surviving uint8", "flagged runs"],
                          [[m, f"{np.mean([r['max_abs_over_eps'] for r in rs]):.2f}",
                            f"{100 * np.mean([r['survival'] for r in rs]):.1f}%",
                            f"{sum(bool(r.get('flag')) for r in rs)} of {len(rs)}"] for m in methods for rs in [sel(m)]])
    sr_cols = [c for c in rows[0] if c.startswith("SR_")]
    sr = tables.markdown(["method", *sr_cols],
                         [[m, *(f"{100 * np.mean([r[c] for r in rows if r['method'] == m]):.1f}%" for c in sr_cols)]
                          for m in methods])
    tt = tables.markdown(["clip", *(f"p (ME_{o})" for o in objs), *(f"UniAda − UniEqual ME_{o}" for o in objs)])
    if "uniada" in methods and "uniequal" in methods:
        for clip in clips + ["average"]:
            pick = (lambda m, c: get(m, clip, c)) if clip != "average" else per_run_avg
            ps = [_p(welch_t(pick("uniada", col[o]), pick("uniequal", col[o]))) for o in objs]
            ds = [f"{np.mean(pick('uniada', col[o])) - np.mean(pick('uniequal', col[o])):+.4f} {units.unit(o)}"
                  for o in objs]
            tt.append(tables.row([clip, *ps, *ds]))
    else:
        tt.append("| (not run: needs both uniada and uniequal) |" + " |" * (2 * len(objs)))
    return {"me": "\n".join(me), "sr": "\n".join(sr), "ttest": "\n".join(tt), "injection": "\n".join(inj)}


def _p(p: float) -> str:
    return "NA (identical runs)" if math.isnan(p) else f"{p:.3g}"


def write_outputs(out_dir: Path, rows: list[dict], tables: dict[str, str], header: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / "offline_results.csv", out_dir / "offline_report.md"
    write_csv(csv_path, rows)
    md = (f"# Offline attack evaluation\n\n{header}\n\n## Mean error (mean ± std over runs)\n\n{tables['me']}\n\n"
          f"## What reached the frames (mean over clips and runs)\n\n{tables['injection']}\n\n"
          "⚠ marks a cell with a flagged run: a perturbation that rounds to zero on every pixel, or an ME of "
          "exactly 0 — no measurement.\n\n"
          f"## Success rate (mean over clips and runs)\n\n{tables['sr']}\n\n"
          f"## UniAda vs UniEqual, two-sample t-test over runs\n\n{tables['ttest']}\n\n"
          f"![success-rate ladder](sr_ladder.png)\n\n"
          + ("![UniAda ME and AWS weights](aws_trace.png)\n" if (out_dir / "aws_trace.png").exists() else ""))
    write_text(md_path, md)
    return [csv_path, md_path]


def plot_sr_ladder(path: Path, rows: list[dict], units: Units) -> Path:
    """PNG: success rate at each threshold of the ladder, per method, for steering and acceleration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, obj in ((axes[0], "steer"), (axes[1], "acc")):
        cols = [c for c in rows[0] if c.startswith(f"SR_{obj}@")]
        th = [float(c.split("@")[1].removesuffix(units.slug(obj))) for c in cols]
        for m in methods:
            ax.plot(th, [100 * np.mean([r[c] for r in rows if r["method"] == m]) for c in cols], marker="o",
                    label=m)
        ax.set_xlabel("threshold δ (" + ("degrees" if obj == "steer" else units.acc_unit) + ")")
        ax.set_ylabel("success rate (% of frames)")
        ax.set_ylim(-2, 102)
        ax.set_title("steering" if obj == "steer" else "acceleration objective")
    axes[1].legend(fontsize=8)
    fig.suptitle("Success-rate ladder (signed error beyond δ in the attack direction)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    plt.close(fig)
    return path


def plot_traces(path: Path, traces: dict[str, np.ndarray], objectives=("steer", "acc"), units: Units = Units(),
                title: str = "UniAda search") -> Path:
    """PNG of the clip ME per objective and the AWS weights during the search (like the paper's AWS figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    epochs, me = np.asarray(traces["epoch"]), np.asarray(traces["clip_me"])
    ax = axes[0]
    for k, o in enumerate(objectives):
        label = f"{o} ME ({units.unit(o)})"
        ax.plot(epochs, me[:, k] * units.scale(o), marker="o", ms=3, label=label)
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xlabel("epoch")
    ax.set_ylabel("signed mean error on the clip")
    ax.set_title("ME during the search")
    ax.legend()
    ax = axes[1]
    w = np.asarray(traces["weights"])
    for k, o in enumerate(objectives):
        ax.plot(np.arange(len(w)), w[:, k], label=f"a_{o}")
    ax.set_xlabel("step (mini-batch)")
    ax.set_ylabel("AWS weight")
    ax.set_ylim(0, 1)
    ax.set_title("AWS weights")
    ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    plt.close(fig)
    return path
