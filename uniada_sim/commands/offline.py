"""``uniada-sim offline``: every method on real or recorded clips, the paper's ME / SR tables, resumable
from ``<out>/rows.jsonl``."""
from __future__ import annotations

from pathlib import Path
import time

from uniada_sim.atomic import OutputLock, claim_folder, interrupted, settings_digest
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.errors import UsageError
from uniada_sim.errors import warn
from uniada_sim.evaluation.conditions import directions_or_default
from uniada_sim.evaluation.offline import evaluate_offline, plot_sr_ladder, plot_traces, summary_tables, write_outputs
from uniada_sim.evaluation.report import defence_line, directions_line, settings_line
from uniada_sim.storage.artifact import load_perturbation, victim_record


def offline_settings(victim, clips, methods, eps: float, runs: int, seed: int, directions, presets, params) -> dict:
    """Everything an offline report depends on: the clips by the content of their frames, not their paths."""
    return {"command": "offline", "victim": victim.name, "weights_sha256": victim.fingerprint,
            "precision": victim.precision, "methods": list(methods), "eps": eps, "runs": runs, "seed": seed,
            "clips": [[c.name, c.content_sha256] for c in clips],
            "directions": directions, "presets": presets, "params": params}



def offline(victim, clips, methods, settings: AttackSettings, runs: int, *, out_dir: Path | None = None,
            overwrite: bool = False) -> list[dict]:
    """Every method × clip × run: the paper's ME / SR tables, t-tests, figures and every run's artifact
    in ``out_dir`` (default ``runs/offline/<victim>-<digest of the settings>``; resumable from
    ``rows.jsonl``; a folder holding the report of other settings is refused unless ``overwrite``).
    Returns the rows."""
    t_start = time.perf_counter()
    eps, seed, device = settings.eps, settings.seed, settings.device
    directions = directions_or_default(settings.directions)
    presets = {m: settings.preset(m) for m in methods}
    params = {m: settings.params_of(m) or {} for m in methods}
    units, label = victim.units, victim.label
    claimed = offline_settings(victim, clips, methods, eps, runs, seed, directions, presets, params)
    out_dir = Path(out_dir or Path("runs/offline") / f"{victim.name}-{settings_digest(claimed)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = "; ".join(settings_line(m, presets[m], params[m]) for m in methods)
    print(f"victim: {label}")
    print(f"{directions_line(directions)}; {settings}")
    try:
        with OutputLock(out_dir):
            claim_folder(out_dir, claimed, overwrite)
            made_as = AttackSettings(eps, presets, params, directions, seed, device)
            rows = evaluate_offline(victim.model.to(device), clips, methods, made_as, runs, units, out_dir=out_dir,
                                    victim=victim_record(victim, described=True), warn=warn)
    except KeyboardInterrupt:
        raise interrupted(out_dir / "rows.jsonl", "runs") from None
    except (ValueError, TypeError) as err:  # an attack refusing its settings on these frames
        raise UsageError(str(err)) from None
    tables = summary_tables(rows, units)
    plot_sr_ladder(out_dir / "sr_ladder.png", rows, units)
    first = next((r for r in rows if r["method"] == "uniada" and r.get("artifact")), None)
    if first is not None:  # the AWS figure from the first UniAda run's own traces
        pert = load_perturbation(first["artifact"], traces=True)
        plot_traces(out_dir / "aws_trace.png", pert.traces, pert.metadata["hyperparameters"]["objectives"],
                    units, title=f"UniAda on {label}, {first['clip']}, eps={eps:g}, run 0")
    frames_total = sum(len(c.frames) for c in clips) * runs * len(methods)
    elapsed = time.perf_counter() - t_start
    source = ", ".join(c.source for c in clips)
    longest = max(len(c.frames) for c in clips)
    header = (f"Victim `{label}` (weights `{victim.fingerprint[:12]}`), data `{source}`, "
              f"{len(clips)} clip(s) of up to {longest} frames, eps = {eps:g} levels, {runs} runs, "
              f"{elapsed:.1f} s wall ({frames_total / max(elapsed, 1e-9):.3g} attacked frames/s over all methods and "
              f"runs), seeds {seed}..{seed + runs - 1}. {directions_line(directions).capitalize()}. "
              f"Methods: {settings}. Steering in degrees (x{units.steer_deg:.2f} per normalised unit), acceleration "
              f"objective in {units.acc_unit} (x{units.acc_scale:g}). Artifacts: `{out_dir / 'artifacts'}`."
              + (f" {units.note}" if units.note else "") + (f" {defence_line(victim)}" if victim.defences else "")
              + "".join(f" Note: {c.note}." for c in clips if c.note))
    print(header)
    for key in ("me", "injection", "sr", "ttest"):
        print(tables[key])
    for p in write_outputs(out_dir, rows, tables, header):
        print(f"wrote {p}")
    flagged = sum(bool(r.get("flag")) for r in rows)
    if flagged:
        warn(f"{flagged} of {len(rows)} runs are no measurement (⚠ in the report): see the 'flag' column")
    return rows, out_dir
