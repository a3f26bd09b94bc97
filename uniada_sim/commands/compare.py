"""``uniada-sim compare``: paired episodes per condition on the same seeds, the report with intervals,
McNemar and the verdicts, resumable from ``<out>/episodes.jsonl``."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from uniada_sim.atomic import OutputLock, claim_folder, file_sha256, interrupted, settings_digest
from uniada_sim.commands.conditions import check_directions
from uniada_sim.errors import warn
from uniada_sim.evaluation.closed_loop import Trial, evaluate
from uniada_sim.evaluation.summary import summarise
from uniada_sim.evaluation.conditions import (GOALS, ONLINE_ATTACKS, WORLD_MODES, ConditionName, directions_or_default,
                                              goal_words)
from uniada_sim.evaluation.reliability import OTHER, WHITE_BOX, check_line, flags, gradient_check
from uniada_sim.evaluation.report import (artifact_line, artifact_spread, count, defence_line, markdown_table,
                                          metrics_table, verdicts, world_line, world_table, write_report)
from uniada_sim.generation.generate import generation_clip
from uniada_sim.sim.config import load_scenario
from uniada_sim.sim.units import scenario_units
from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.storage.texture import load_texture
from uniada_sim.workers import Pool


def reliability_check(victim, scenario: str, conditions) -> dict | None:
    """The gradient check (:mod:`~uniada_sim.evaluation.reliability`) on the frames universal attacks are
    made from, when a gradient attack is among ``conditions``; None otherwise."""

    if not any(c.mode in ("universal", "world", "world-oracle", *ONLINE_ATTACKS) for c in conditions):
        return None
    clip = generation_clip(victim, scenario)
    return gradient_check(victim, clip.frames, clip.speeds)



def attack_kind(victim, c) -> str | None:
    """``white-box`` (made on this victim's gradient), ``other`` (a transfer artifact, a gradient-free
    search) or None (clean, noise and texture controls: no attack)."""

    if c.mode in ONLINE_ATTACKS:
        return WHITE_BOX
    if c.mode in ("universal", "world", "world-oracle"):
        if c.name == "lines-search":
            return OTHER
        if c.mode == "universal":
            made = load_perturbation(c.perturbation).metadata.get("victim_fingerprint")
        else:
            made = load_texture(c.perturbation).metadata.get("victim_fingerprint")
        return WHITE_BOX if made == victim.fingerprint else OTHER
    return None



def condition_flags(victim, conditions, summary: dict, check: dict | None) -> list[str]:
    """The reliability flags of a comparison: the gradient check's, and gradient masking suspected when a
    transfer or gradient-free attack fails the victim more often than every white-box one."""

    by_eps: dict[float, dict] = {}  # attacks are compared at one eps; the painted-lines search has no bound
    for c in conditions:
        kind = attack_kind(victim, c)
        if kind and c.name in summary and c.name != "lines-search":
            s = summary[c.name]
            by_eps.setdefault(c.eps, {})[c.name] = (round(s["failure_rate"] * s["episodes"]), kind)
    out = flags(check)
    for failures in by_eps.values():
        out += flags(None, failures)
    return out



def compare_settings(trial: Trial) -> dict:
    """Everything a comparison's report depends on (its folder is keyed on it and records it in
    ``settings.json``): the victim's weights and arithmetic, the scenario file's values, the conditions
    (artifacts by content), the episodes and seeds, the attack's directions."""

    victim, scenario = trial.victim, trial.scenario
    return {"command": "compare", "victim": victim.name, "weights_sha256": victim.fingerprint,
            "precision": victim.precision, "spec_options": victim.spec.partition("?")[2], "scenario": Path(scenario).stem,
            "scenario_values": load_scenario(scenario).values,
            "conditions": [[c.name, c.mode, c.eps, c.perturbation and file_sha256(c.perturbation)]
                           + ([c.surface] if c.surface else []) for c in trial.conditions],
            "episodes": trial.episodes, "seed": trial.seed, "directions": trial.directions,
            "allow_transfer": trial.allow_transfer, **({"metrics": list(trial.metrics)} if trial.metrics else {})}



def compare_out_dir(trial: Trial, eps: float, settings: dict | None = None) -> Path:
    """``runs/compare/<victim>-<scenario>-eps<eps>-n<episodes>-s<seed>-<digest of the settings>``: a
    comparison of other conditions, episodes, seeds or weights never lands in this folder."""
    settings = settings or compare_settings(trial)
    return (Path("runs/compare") / f"{trial.victim.name}-{Path(trial.scenario).stem}"
            f"{f'-eps{eps:g}' if at_eps(trial.conditions, eps) else ''}-n{trial.episodes}-s{trial.seed}-"
            f"{settings_digest(settings)}")



def _first_at(name: str, eps: float) -> bool:
    """``name`` is the first artifact of a universal method at ``eps`` (``uniada@2``, not ``uniada@2#2``)."""
    n = ConditionName.parse(name)
    return n.eps == eps and n.artifact == 1


def at_eps(conditions, eps: float) -> list[str]:
    """The names of the conditions that attack at ``eps`` (noise, the online attackers, a universal one made
    for it); world conditions and given artifacts do not."""
    return [c.name for c in conditions if c.mode in ("noise-uniform", "noise-sign", *ONLINE_ATTACKS) or
            (c.mode == "universal" and _first_at(c.name, eps))]



def compare(trial: Trial, *, out_dir: Path | None = None, pool: Pool = Pool(), eps: float = 2.0,
            video: Path | None = None, overwrite: bool = False) -> tuple[dict, Path, list[dict]]:
    """Paired clean / attacked episodes of ``trial``'s conditions; prints verdicts and the table and writes the
    report (linking ``video`` if one was written; ``eps`` [pixel levels] names the folder and the figure).
    Returns (summary, output folder, rows). A folder holding the report of other settings is refused unless
    ``overwrite`` (:func:`~uniada_sim.atomic.claim_folder`)."""

    trial = replace(trial, directions=directions_or_default(trial.directions))
    victim, scenario, conditions, episodes, seed = (trial.victim, trial.scenario, trial.conditions, trial.episodes,
                                                    trial.seed)
    directions, metrics = trial.directions, trial.metrics
    check_directions(conditions, directions, trial.allow_transfer)
    settings = compare_settings(trial)
    out_dir = out_dir or compare_out_dir(trial, eps, settings=settings)
    units = scenario_units(scenario)
    try:
        with OutputLock(out_dir):
            claim_folder(out_dir, settings, overwrite)
            rows, _ = evaluate(trial, out_dir=out_dir, pool=pool, desc="compare")
    except KeyboardInterrupt:
        raise interrupted(out_dir / "episodes.jsonl", "episodes") from None
    summary = summarise(rows)
    check = reliability_check(victim, scenario, conditions)
    flags = condition_flags(victim, conditions, summary, check)
    for f in flags:
        warn(f)
    pairs = count(episodes, 'paired episode')
    seeds = f"seeds {seed}..{seed + episodes - 1}" if episodes > 1 else f"seed {seed}"
    header = (f"Victim `{victim.label}` (weights `{victim.fingerprint[:12]}`, {victim.precision}) on `{scenario}`, "
              f"{pairs}, {seeds}. Attack goal: "
              f"{' and '.join(goal_words(directions))} (the online ME counts the victim's attacked "
              "minus clean action in those directions; a crash or an off-road exit is a failure). Conditions: "
              + ", ".join(f"{c.name} — {GOALS.get(c.mode, 'no attack')}"
                          + (f" (`{c.perturbation}`: {artifact_line(c.perturbation)})" if c.mode == "universal" else "")
                          + (f" ({world_line(c)})" if c.mode in WORLD_MODES else "")
                          for c in conditions)
              + f". Steering in deg (x{units.steer_deg:.2f} per normalised unit), acceleration in m/s²."
              + (f"\n\n{defence_line(victim)} {check_line(check)}" if check else "")
              + "".join(f"\n\n**⚑ {f}**" for f in flags)
              + "".join(f"\n\n{line}" for line in artifact_spread(summary))
              + world_table(summary))
    print(header)
    for v in verdicts(summary):
        print(v)
    print(markdown_table(summary))
    if metrics:
        print(metrics_table(summary))
    attacking = at_eps(conditions, eps)
    title = (f"{victim.name} on {Path(scenario).stem}: closed-loop failures\n{pairs}"
             + (f", eps = {eps:g} levels ({', '.join(attacking)})" if attacking else ""))
    for p in write_report(out_dir, rows, summary, header, title, video=video):
        print(f"wrote {p}")
    return summary, out_dir, rows
