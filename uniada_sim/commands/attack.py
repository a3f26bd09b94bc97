"""``uniada-sim attack``: one universal perturbation generated offline from a clip, saved as an artifact."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from uniada_sim.atomic import OutputLock, file_sha256
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.errors import UsageError
from uniada_sim.errors import warn
from uniada_sim.evaluation.conditions import directions_or_default
from uniada_sim.evaluation.offline import artifact_metadata, describe_result, noop_flags, plot_traces, run_attack
from uniada_sim.evaluation.report import defence_line, directions_line, settings_line
from uniada_sim.storage.artifact import save_perturbation, victim_record


def attack(victim, clip, method: str, settings: AttackSettings, out: Path, *, recording: Path | None = None,
           plot: Path | None = None):
    """One perturbation of ``method`` from one clip, made as ``settings`` say, measured and saved as an artifact
    (holding ``<out>.lock`` while it runs: one writer per artifact); returns the AttackResult."""
    with OutputLock.for_file(out):
        return _attack(victim, clip, method, settings, out, recording, plot)



def _attack(victim, clip, method: str, settings: AttackSettings, out: Path, recording, plot):
    eps, seed = settings.eps, settings.seed
    preset, params = settings.preset(method), settings.params_of(method)
    directions = directions_or_default(settings.directions)
    units = victim.units
    print(f"{settings_line(method, preset, params or {})}; {directions_line(directions)}")
    if victim.defences:
        print(defence_line(victim))
    try:
        result, metrics = run_attack(victim.model, clip, method, replace(settings, directions=directions), units,
                                     progress=True)
    except (ValueError, TypeError) as err:  # an attack refusing its settings on these frames
        raise UsageError(str(err)) from None
    meta = artifact_metadata(result, metrics, clip, eps, seed, units, victim_record(victim, described=True), preset, directions,
                             recording=str(recording) if recording else clip.source,
                             recording_sha256=file_sha256(recording) if recording else None, scenario=victim.scenario)
    save_perturbation(out, result.tau, meta, result.traces)
    print(f"{method} eps={eps:g} on {clip.name} ({len(clip.frames)} frames, {result.wall_time_s:.1f} s)")
    print(f"  {describe_result(result)}")
    for obj, m in metrics.items():
        sr = ", ".join(f">{k}: {100 * v:.0f}%" for k, v in m["SR"].items())
        print(f"  {obj:<5} ME {m['ME']:+.3f} {units.unit(obj)}   SR {sr}")
    for flag in noop_flags(result, metrics):
        warn(f"{method} on {clip.name}: {flag}")
    if "weights" in result.traces and len(result.traces["weights"]):
        w = np.asarray(result.traces["weights"])
        print("  AWS weights: " + ", ".join(f"a_{o} {w[:, k].min():.3f}..{w[:, k].max():.3f} (final {w[-1, k]:.3f})"
                                            for k, o in enumerate(result.params["objectives"])))
    print(f"wrote {out}")
    if plot and "clip_me" in result.traces:
        plot_traces(plot, result.traces, result.params["objectives"], units,
                    title=f"{method} on {victim.name}, eps={eps:g}")
        print(f"wrote {plot}")
    return result
