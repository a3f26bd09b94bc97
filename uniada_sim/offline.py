"""Offline evaluation: attack recorded clips, report ME / SR like the paper, compare methods.

A clip is a run of consecutive frames of one recorded episode (default: the
first 60 frames of episodes 0, 1, 2, ...). Every method runs ``runs`` times
per clip with seeds ``seed + run``; UniAda vs UniEqual is compared by a
two-sample t-test over the runs (per clip, and on the per-run averages over
clips), as the paper does.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .atomic import write_csv, write_text
from .attacks import ATTACKS, get_attack
from .metrics import Units, attack_metrics


@dataclass
class Clip:
    name: str
    frames: np.ndarray      # uint8 (N, H, W, 3)
    speeds: np.ndarray      # float32 (N,) m/s
    source: str             # where the frames came from


def dataset_clips(specs: list[str], clip_len: int | None = None) -> list[Clip]:
    """Clips from dataset loaders (``carla100:PATH`` ...), decoded once; measurements = [speed, command]."""
    from .datasets import load_clip

    clips = []
    for spec in specs:
        dc = load_clip(spec)
        n = len(dc) if clip_len is None else min(len(dc), clip_len)
        speed = dc.labels.get("speed_ms", np.zeros(len(dc)))[:n]
        command = dc.labels.get("command", np.full(len(dc), 2))[:n]
        meas = np.stack([speed, command], 1).astype(np.float32)
        clips.append(Clip(dc.name, dc.frames[:n], meas, dc.source))
    return clips


def recording_clips(path: str | Path, n_clips: int = 1, clip_len: int = 60, first_episode: int = 0) -> list[Clip]:
    """Clips of ``clip_len`` frames from consecutive episodes of a recording (shorter episodes give all frames)."""
    from .recording import Recording

    clips = []
    with Recording(path) as rec:
        if len(rec) == 0:
            raise ValueError(f"{path}: the recording holds no episodes")
        for i in range(first_episode, min(len(rec), first_episode + n_clips)):
            ep = rec.episode(i)
            stop = min(len(ep), clip_len)
            if stop == 0:
                continue
            clips.append(Clip(f"ep{i:03d}[0:{stop}]", ep.frames[0:stop], ep.speeds[0:stop],
                              f"{path}#episode{i}"))
    if not clips:
        raise ValueError(f"{path}: no frames in episodes {first_episode}..{first_episode + n_clips - 1}")
    return clips


def bind_clips(model, clips: list[Clip]) -> list[Clip]:
    """Victims with per-frame side inputs computed from the clean clip (MotionTransformer's optical
    flow) build them once here; their clips get the frame index as an extra measurement column."""
    if not hasattr(model, "bind_clips"):
        return clips
    metas = model.bind_clips([(c.frames, c.speeds) for c in clips])
    return [replace(c, speeds=m) for c, m in zip(clips, metas)]


def run_attack(model, clip: Clip, method: str, eps: float, seed: int, units: Units, device: str = "cpu",
               directions=None, progress=False, **kwargs):
    """Generate one perturbation on a clip and measure it. Returns (AttackResult, metrics dict)."""
    attack = get_attack(method, model, eps=eps, seed=seed, device=device, directions=directions, **kwargs)
    result = attack.generate(clip.frames, clip.speeds, progress=progress)
    f, s = attack._check_inputs(clip.frames, clip.speeds)
    clean = attack.predict(f, s).cpu().numpy()
    adv = attack.predict(f, s, torch.as_tensor(result.tau, device=attack.device)).cpu().numpy()
    metrics = attack_metrics(clean, adv, {"steer": attack_dir(directions, "steer"),
                                          "acc": attack_dir(directions, "acc")}, units)
    return result, metrics


def attack_dir(directions, objective):
    return int((directions or {}).get(objective, 1))


def welch_t(a, b) -> float:
    """Two-sided p-value of a two-sample t-test (Welch); nan when undefined."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2 or (np.std(a) == 0 and np.std(b) == 0):
        return float("nan")
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def evaluate_offline(model, clips: list[Clip], methods: list[str], eps: float, runs: int, seed: int,
                     units: Units, device: str = "cpu", log=print, results_path: Path | None = None):
    """All methods x clips x runs. Rows are appended to ``results_path`` (JSON lines) as they finish,
    and rows already there are reused, so an interrupted evaluation resumes."""
    done: dict[tuple, dict] = {}
    if results_path and results_path.is_file():
        for line in results_path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                done[(r["method"], r["clip"], r["run"], r["eps"])] = r
    rows = []
    for method in methods:
        if method not in ATTACKS:
            raise ValueError(f"unknown method {method!r}; expected one of {sorted(ATTACKS)}")
        for clip in clips:
            for run in range(runs):
                key = (method, clip.name, run, eps)
                if key in done:
                    rows.append(done[key])
                    continue
                res, m = run_attack(model, clip, method, eps, seed + run, units, device)
                row = {"method": method, "clip": clip.name, "run": run, "eps": eps, "seed": seed + run,
                       "ME_steer_deg": m["steer"]["ME"], "ME_acc_ms2": m["acc"]["ME"],
                       "ME_acc_kmh": m["acc"]["ME_kmh"],
                       **{f"SR_steer@{k}deg": v for k, v in m["steer"]["SR"].items()},
                       **{f"SR_acc@{k}ms2": v for k, v in m["acc"]["SR"].items()},
                       "wall_time_s": res.wall_time_s}
                rows.append(row)
                log(f"{method:<14} {clip.name:<14} run {run}: ME steer {row['ME_steer_deg']:+.3f} deg, "
                    f"acc {row['ME_acc_ms2']:+.3f} m/s^2 ({res.wall_time_s:.1f} s)")
                if results_path:
                    with open(results_path, "a") as fh:
                        fh.write(json.dumps(row) + "\n")
    return rows


def summary_tables(rows: list[dict], units: Units) -> dict[str, str]:
    """Markdown tables: ME per clip and average, SR ladder averages, t-tests UniAda vs UniEqual."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    clips = list(dict.fromkeys(r["clip"] for r in rows))
    runs = sorted({r["run"] for r in rows})

    def get(method, clip, col):
        return [r[col] for r in rows if r["method"] == method and r["clip"] == clip]

    def per_run_avg(method, col):
        return [np.mean([r[col] for r in rows if r["method"] == method and r["run"] == k]) for k in runs]

    me = ["| clip | " + " | ".join(f"{m} ME_S (deg) | {m} ME_A (m/s², km/h)" for m in methods) + " |",
          "|---" * (1 + 2 * len(methods)) + "|"]
    for clip in clips + ["average"]:
        cells = []
        for m in methods:
            s = get(m, clip, "ME_steer_deg") if clip != "average" else per_run_avg(m, "ME_steer_deg")
            a = get(m, clip, "ME_acc_ms2") if clip != "average" else per_run_avg(m, "ME_acc_ms2")
            cells += [f"{np.mean(s):+.3f} ± {np.std(s):.3f}",
                      f"{np.mean(a):+.3f} ({np.mean(a) * 3.6:+.2f} km/h)"]
        me.append(f"| {clip} | " + " | ".join(cells) + " |")
    sr_cols = [c for c in rows[0] if c.startswith("SR_")]
    sr = ["| method | " + " | ".join(sr_cols) + " |", "|---" * (1 + len(sr_cols)) + "|"]
    for m in methods:
        sr.append(f"| {m} | " + " | ".join(f"{100 * np.mean([r[c] for r in rows if r['method'] == m]):.1f}%"
                                            for c in sr_cols) + " |")
    tt = ["| clip | p (ME_S) | p (ME_A) | UniAda − UniEqual ME_S | UniAda − UniEqual ME_A |", "|---|---|---|---|---|"]
    if "uniada" in methods and "uniequal" in methods:
        for clip in clips + ["average"]:
            pick = (lambda m, c: get(m, clip, c)) if clip != "average" else per_run_avg
            ps = welch_t(pick("uniada", "ME_steer_deg"), pick("uniequal", "ME_steer_deg"))
            pa = welch_t(pick("uniada", "ME_acc_ms2"), pick("uniequal", "ME_acc_ms2"))
            ds = np.mean(pick("uniada", "ME_steer_deg")) - np.mean(pick("uniequal", "ME_steer_deg"))
            da = np.mean(pick("uniada", "ME_acc_ms2")) - np.mean(pick("uniequal", "ME_acc_ms2"))
            tt.append(f"| {clip} | {_p(ps)} | {_p(pa)} | {ds:+.4f} deg | {da:+.4f} m/s² |")
    return {"me": "\n".join(me), "sr": "\n".join(sr), "ttest": "\n".join(tt)}


def _p(p: float) -> str:
    return "NA (identical runs)" if math.isnan(p) else f"{p:.3g}"


def write_outputs(out_dir: Path, rows: list[dict], tables: dict[str, str], header: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / "offline_results.csv", out_dir / "offline_report.md"
    write_csv(csv_path, rows)
    md = (f"# Offline attack evaluation\n\n{header}\n\n## Mean error (mean ± std over runs)\n\n{tables['me']}\n\n"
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
    for ax, obj, unit in ((axes[0], "steer", "deg"), (axes[1], "acc", "ms2")):
        cols = [c for c in rows[0] if c.startswith(f"SR_{obj}@")]
        th = [float(c.split("@")[1].replace(unit, "")) for c in cols]
        for m in methods:
            ax.plot(th, [100 * np.mean([r[c] for r in rows if r["method"] == m]) for c in cols], marker="o",
                    label=m)
        ax.set_xlabel("threshold δ (" + ("degrees" if obj == "steer" else "m/s²") + ")")
        ax.set_ylabel("success rate (% of frames)")
        ax.set_ylim(-2, 102)
        ax.set_title("steering" if obj == "steer" else "acceleration")
    axes[1].legend(fontsize=8)
    fig.suptitle("Success-rate ladder (signed error beyond δ in the attack direction)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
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
        label = "steering ME (deg)" if o == "steer" else "acceleration ME (m/s²)"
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
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
