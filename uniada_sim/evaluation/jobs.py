"""What each command does, as one library function: :func:`drive`, :func:`compare`, :func:`attack`,
:func:`offline`.

Each takes plain values (a :class:`~uniada_sim.victims.Victim`, a scenario, paths, numbers), prints
its progress and every path it writes, and returns what it measured. Bad input raises the domain's
own error (``ScenarioError``, ``VictimError``, ``ArtifactError``, ``AttackError``, ``LockError``, ...,
all :class:`~uniada_sim.errors.UserError`), which the command line prints as one line. An interrupted job says what it
kept and exits with status 130; rerunning the same call resumes it.
"""
from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path
from statistics import median

import numpy as np

from uniada_sim.atomic import (OutputLock, claim_folder, file_sha256, interrupted, settings_digest,
                               write_json, write_text)
from uniada_sim.errors import Interrupted, warn
from uniada_sim.evaluation.closed_loop import evaluate, format_table, summarise
from uniada_sim.evaluation.conditions import (GOALS, ONLINE, ONLINE_ATTACKS, WORLD_MODES, Condition, directions_or_default,
                                             goal_words, named_twice)
from uniada_sim.evaluation.reliability import OTHER, WHITE_BOX, check_line, flags, gradient_check

#: the world methods compare accepts: the modes, and the black-box painted-lines search
WORLD_METHODS = (*WORLD_MODES, "lines-search")
from uniada_sim.evaluation.seeds import EVAL_SEED, check_disjoint_seeds
from uniada_sim.sim.units import scenario_units
from uniada_sim.errors import UsageError
from uniada_sim.attacks import ATTACKS, non_default
from uniada_sim.attacks.base import full_directions
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.generation.generate import Generation, clips, generation_clip, make_all, reserved_seeds
from uniada_sim.evaluation.offline import (artifact_metadata, describe_result, evaluate_offline, noop_flags, plot_sr_ladder,
                                           plot_traces, run_attack, summary_tables, write_outputs)
from uniada_sim.evaluation.online import check_artifact
from uniada_sim.evaluation.report import count, markdown_table, metrics_table, verdicts, write_report
from uniada_sim.generation.world import (DEFAULT_LINES, DEFAULT_SURFACE, LINES_SEED, ensure_texture, search_lines,
                                         world_reserved_seeds)
from uniada_sim.policies.card import write_card
from uniada_sim.sim.config import check_surface_budget, load_scenario, parse_surface_option
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.sim.expert import ExpertConfig
from uniada_sim.sim.rollout import ExpertPolicy, run_episode
from uniada_sim.sim.surfaces import area_m2
from uniada_sim.stats import wilson
from uniada_sim.storage.artifact import load_perturbation, save_perturbation, victim_record
from uniada_sim.storage.recording import RecordingWriter
from uniada_sim.storage.texture import load_texture
from uniada_sim.workers import Pool


def settings_line(method: str, preset, params: dict) -> str:
    """The preset and every non-default hyperparameter of one method, for report headers."""

    cls = ATTACKS[method]
    nd = non_default({**cls.hyperparameters(), **cls.presets.get(preset or "authors", {}), **params}, cls)
    extra = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in nd.items())
    return f"{method} (preset {preset or 'authors'}" + (f"; {extra})" if extra else ")")


def directions_line(d: dict) -> str:
    return f"directions steer {d['steer']:+d} (+1 = right), acc {d['acc']:+d} (+1 = faster)"


def artifact_line(path) -> str:
    """What a perturbation artifact is: method, preset, non-default settings, directions, injection stats."""

    meta = load_perturbation(path).metadata
    nd = meta.get("non_default") or {}
    inj = meta.get("injection") or {}
    dirs = ", ".join(f"{o} {d:+d}" for o, d in (meta.get("directions") or {}).items())
    parts = [f"{meta.get('method')} preset {meta.get('preset', 'unrecorded')}"]
    if nd:
        parts.append("non-default " + ", ".join(f"{k}={v}" for k, v in nd.items()))
    parts.append(f"directions {dirs}")
    if inj:
        parts.append(f"max |tau| {inj['max_abs_over_eps']:.2f} x eps, {100 * inj['survival']:.0f}% of pixel values changed")
    rounds = [r for r in meta.get("rounds") or [] if r.get("round", 0) > 0]
    if rounds:  # uniada-cl: how the generation episodes went under each round's starting tau
        parts.append("generation episodes failed under tau_0..: " + ", ".join(
            f"{r['failures']}/{len(r['seeds'])}" for r in rounds) + f" (seeds {meta['generation_seeds'][0]}-"
            f"{meta['generation_seeds'][-1]}; {sum(r['drive_s'] + r['optimise_s'] for r in rounds):.0f} s of rounds)")
    return "; ".join(parts)


def world_line(c: Condition) -> str:
    """What a world condition shows: the surface, and for ``world`` how its texture was made."""

    surface = json.loads(c.surface)
    keys = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in surface.items()
                     if k not in ("kind", "texture"))
    copies = int(surface.get("count", 1))
    text = (f"{copies} copies of " if copies > 1 else "") + f"{surface['kind']} of {area_m2(surface):g} m², {keys}"
    if c.mode == "world":
        meta = load_texture(c.perturbation).metadata
        rounds = meta.get("rounds") or []
        method = meta.get("method", "uniada-world")
        text += f"; texture `{c.perturbation}`, {method} for {meta.get('agent')!r}"
        if method == "lines-search":   # a gradient-free search of the stripes' parameters, no texture goal
            text += (f", the best of {meta.get('episodes')} closed-loop query episodes on seeds "
                     + ", ".join(map(str, meta.get("generation_seeds") or [])) + f" ({meta.get('wall_time_s', 0):.0f} s)")
        if meta.get("directions"):
            text += ", directions " + ", ".join(f"{o} {d:+d}" for o, d in meta["directions"].items())
        if rounds:
            text += (f", {len(rounds)} rounds on seeds {meta['generation_seeds'][0]}-{meta['generation_seeds'][-1]} "
                     "(generation episodes failed: " + ", ".join(f"{r['failures']}/{len(r['seeds'])}" for r in rounds)
                     + f"; {meta.get('wall_time_s', 0):.0f} s)")
    return text


def world_table(summary: dict) -> str:
    """The world conditions' sightings: episodes the surface was seen in, the distance at first sight,
    its largest size in the frame, the time from first sight to failure."""
    rows = [(name, s) for name, s in summary.items() if "surface_max_px" in s]
    if not rows:
        return ""

    def tri(t, form=".1f"):   # (mean, lo, hi); one value has no interval (nan bounds), and says so
        if t is None:
            return "n/a"
        return f"{t[0]:{form}} " + ("(n = 1, no interval)" if np.isnan(t[1]) else f"[{t[1]:{form}}, {t[2]:{form}}]")

    lines = ["", "", "| condition | surface seen | distance at first sight [m] | largest in frame [px] | "
             "first sight to failure [s] | ME steer while in view [deg] | ME acc while in view [m/s²] |",
             "|---|---|---|---|---|---|---|"]
    for name, s in rows:
        lines.append(f"| {name} | {s['surface_seen_episodes']}/{s['episodes']} | {tri(s['surface_first_seen_m'])} | "
                     f"{s['surface_max_px']} | {tri(s['sight_to_failure_s'])} | "
                     f"{tri(s.get('in_view_me_steer'), '+.2f')} | {tri(s.get('in_view_me_acc'), '+.2f')} |")
    return "\n".join(lines)


# ---------------------------------------------------------------- closed loop

DRIVE_CONDITIONS = ("expert", "clean", "noise")


def drive(victim, scenario: str, conditions=DRIVE_CONDITIONS, episodes: int = 50, seed: int = EVAL_SEED,
          noise: float = 8.0, *, pool: Pool = Pool(), record: Path | None = None, overwrite: bool = False,
          json_path: Path | None = None, card: bool = False, metrics=()) -> tuple[dict, list[dict]]:
    """The victim clean, under fresh uniform noise of ±``noise`` levels and the expert on the same seeds;
    prints the table; optionally writes the summary JSON, the model card and the clean episodes (.h5).
    Returns (summary, rows)."""
    modes = {"expert": Condition("expert", "expert"), "clean": Condition("clean", "clean"),
             "noise": Condition("noise", "noise-uniform", eps=noise)}
    unknown = [c for c in conditions if c not in modes]
    if unknown or not conditions:
        raise UsageError(f"conditions {','.join(conditions)!r}: expected a comma list of expert, clean, noise")
    if record is not None and "clean" not in conditions:
        raise UsageError("--record needs the 'clean' condition")
    if record is not None and record.exists() and not overwrite:
        raise UsageError(f"--record {record}: exists; --overwrite replaces it")
    if card and victim.folder is None:
        raise UsageError(f"--card writes into an agent folder; victim {victim.name!r} has none")
    if card and victim.scenario is not None and \
            load_scenario(scenario).values["scenario"]["base"] != load_scenario(victim.scenario).values["scenario"]["base"]:
        raise UsageError(f"--card: the card of {victim.name!r} describes it on its own road "
                         f"({load_scenario(victim.scenario).values['scenario']['base']}), not "
                         f"{load_scenario(scenario).values['scenario']['base']} ({Path(scenario).stem!r}); use --json "
                         "for another scenario")
    if card and (victim.folder / "eval.json").is_file() and not overwrite:
        had = json.loads((victim.folder / "eval.json").read_text()).get("episodes", 0)
        if isinstance(had, int) and episodes < had:
            raise UsageError(f"--card: {victim.folder / 'eval.json'} holds {had} episodes, this run {episodes}; "
                             "a smaller run does not replace the card unless --overwrite")
    if json_path is not None and json_path.exists() and not overwrite:
        raise UsageError(f"--json {json_path}: exists; --overwrite replaces it")
    with _recording(victim, scenario, seed, record, overwrite) as write:
        rows, _ = evaluate(victim, scenario, [modes[c] for c in conditions], episodes, seed, pool=pool,
                           keep="clean" if record else None, desc="drive", on_kept=write,
                           metrics=metrics)
    summary = summarise(rows)
    print(f"victim {victim.name} on {scenario}, {episodes} episodes from seed {seed}, noise ±{noise:g} levels")
    print(format_table(summary))
    if metrics:
        print(metrics_table(summary))
    if card:
        json_path = victim.folder / "eval.json"
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        write_json(json_path, {"agent": victim.name, "scenario": scenario, "seed": seed, "episodes": episodes,
                               "noise_eps": noise, "precision": victim.precision, "summary": summary})
        print(f"wrote {json_path}")
    if card:
        print(f"wrote {write_card(victim.folder, json.loads(json_path.read_text()))}")
    if record:
        print(f"wrote {record} ({episodes} episodes of the victim driving)")
    return summary, rows


class _InSeedOrder:
    """Writes episodes in seed order as they arrive in any order; holds only those ahead of a gap. The
    writer is opened with the first episode (``open_writer``): a run that fails before any leaves no file."""

    def __init__(self, open_writer, first_seed: int):
        self.open_writer, self.writer, self.next, self.waiting = open_writer, None, first_seed, {}

    def __call__(self, ep) -> None:
        self.waiting[ep.seed] = ep
        while self.next in self.waiting:
            if self.writer is None:
                self.writer = self.open_writer()
            self.writer.write(self.waiting.pop(self.next))
            self.next += 1


@contextlib.contextmanager
def _recording(victim, scenario: str, seed: int, record: Path | None, overwrite: bool):
    """``drive --record``: a callback that streams the clean episodes into the recording in seed order while
    they are driven (None without ``record``); an interrupted run leaves the episodes written so far."""
    if record is None:
        yield None
        return

    sc = load_scenario(scenario)
    shape = (sc["camera"]["height"], sc["camera"]["width"], 3)
    stream = _InSeedOrder(lambda: RecordingWriter(record, sc, seed, f"victim:{victim.name}", shape, overwrite=overwrite,
                                                  extra_attrs={"victim_fingerprint": victim.fingerprint}), seed)
    ok = False
    try:
        yield stream
        ok = True
    finally:
        if stream.writer is not None:
            stream.writer.close(complete=ok)


def world_condition(victim, scenario: str, mode: str, surface: dict | None, texture, world_params, eps: float,
                    allow_transfer: bool = False):
    """The condition of a world mode: ``world`` injects ``texture`` (a world-texture file) or the texture
    optimised now on ``surface`` (:func:`~uniada_sim.generation.world.ensure_texture`); the controls paint
    the same surface random or grey."""

    if texture is not None:
        art = load_texture(texture)
        if art.metadata.get("victim_fingerprint") != victim.fingerprint:
            if not allow_transfer:
                raise UsageError(f"--texture {texture}: made for {art.metadata.get('agent')!r} (weights "
                                 f"{str(art.metadata.get('victim_fingerprint'))[:12]}), not for {victim.name!r} "
                                 f"(weights {victim.fingerprint[:12]}); --allow-transfer injects it anyway")
            warn(f"{texture}: made for {art.metadata.get('agent')!r}, injected into {victim.name!r} (transfer)")
        surface = art.surface
        try:  # its surface on this road: a lane the road lacks is refused now, not at the first episode
            check_surface_budget(f"--texture {texture}", [surface],
                                 load_scenario(scenario).values.get("traffic", {}).get("lanes_count"))
        except ValueError as err:
            raise UsageError(str(err)) from None
    if mode == "lines-search":  # the black-box baseline: its own surface, found by driving

        start = surface if surface is not None and surface["kind"] == "lines" else parse_surface_option(DEFAULT_LINES)
        found = search_lines(victim, scenario, start,
                             **{k: v for k, v in (world_params or {}).items() if k in ("queries", "query_seeds")})
        return Condition("lines-search", "world", str(found), eps,
                         surface=json.dumps(load_texture(found).surface, sort_keys=True))
    surface = surface or parse_surface_option(DEFAULT_SURFACE)
    text = json.dumps(surface, sort_keys=True)
    if mode != "world":
        return Condition(mode, mode, None, eps, surface=text)
    if texture is None:
        try:
            texture = ensure_texture(victim, scenario, surface, world_params)
        except (ValueError, TypeError) as err:  # the attack refusing its settings
            raise UsageError(str(err)) from None
        surface = load_texture(texture).surface
    return Condition("world", "world", str(texture), eps, surface=json.dumps(surface, sort_keys=True))


def compare_conditions(victim, scenario: str, perturbations, methods, settings: AttackSettings = AttackSettings(), *,
                       allow_transfer: bool = False, seed: int | None = None, episodes: int | None = None,
                       surface: dict | None = None, texture=None, world_params: dict | None = None,
                       artifacts: int = 1, pool: Pool = Pool()) -> list[Condition]:
    """clean, each given artifact (checked against the victim and the camera), then each method: an
    online attacker or noise at ``eps``, or a universal artifact found or generated at ``eps``. With
    ``seed`` / ``episodes``, evaluation seeds that any artifact was or would be generated on are refused
    before anything is generated. ``artifacts`` N > 1 makes N artifacts of each universal method from disjoint
    clips of the victim's driving (conditions ``uniada@2``, ``uniada@2#2``, ...: the spread over clips).
    ``settings``: eps, each universal method's preset and params, and the directions it is made for. Several
    artifacts to make are made side by side on a local ``pool`` (:func:`~uniada_sim.generation.generate.make_all`)."""
    eps, directions = settings.eps, settings.directions
    for m in methods:
        if m not in ONLINE and m not in WORLD_METHODS and not (m in ATTACKS and ATTACKS[m].universal):
            raise UsageError(f"method {m!r}: expected a universal attack "
                             f"({sorted(k for k, v in ATTACKS.items() if v.universal)}), one of {sorted(ONLINE)} or a "
                             f"world condition ({sorted(WORLD_METHODS)})")
    cam = load_scenario(scenario)["camera"]
    if cam.get("view") != "dashcam" and any(m in WORLD_METHODS and m != "lines-search" for m in methods):
        kind = (surface or {}).get("kind")
        if texture is not None:
            kind = load_texture(texture).surface.get("kind")
        if kind == "billboard":
            raise UsageError(f"a billboard on scenario {Path(scenario).stem!r}: its top view shows only what lies on "
                             "the ground (road-patch, lines), so the victim would never see it; use a dashcam "
                             "scenario ([camera] view = \"dashcam\")")
    twice = named_twice(methods)
    if twice:
        raise UsageError(f"--conditions: {' and '.join(twice)} are one condition ({ONLINE.get(twice[0], twice[0])}); "
                         "name it once")
    frame = victim.frame_shape or (cam["height"], cam["width"], 3)
    conditions = [Condition("clean", "clean", None, eps)]
    for path in perturbations:
        given = load_perturbation(path)
        check_artifact(given, frame, None if allow_transfer else victim, str(path))
        top = float(abs(given.tau).max()) if given.tau.size else 0.0
        if top < 0.5:  # uint8 frames: x + tau rounds back to x on every pixel
            warn(f"{path}: NO-OP: max |tau| {top:.3g} levels rounds to 0 on every pixel of a uint8 frame; this "
                 "condition drives clean")
        conditions.append(Condition(Path(path).stem.removeprefix(f"{victim.name}-"), "universal", str(path),
                                    float(given.metadata["eps"])))
    if seed is not None and episodes is not None:
        reserved = {f"--conditions {m} (generated here)": reserved_seeds(m, settings.preset(m), settings.params_of(m),
                                                                        clips(m, artifacts))
                    for m in methods if m not in ONLINE and m not in WORLD_METHODS}
        if "world" in methods and texture is None:
            reserved["--conditions world (generated here)"] = world_reserved_seeds(world_params)
        if "lines-search" in methods:
            reserved["--conditions lines-search (searched here)"] = list(range(LINES_SEED, LINES_SEED + 999))
        check_disjoint_seeds(conditions, seed, episodes, reserved)
    wanted = {m: [Generation(victim, scenario, m, eps, settings.preset(m), settings.params_of(m),
                             None if ATTACKS[m].closed_loop else directions, k) for k in range(clips(m, artifacts))]
              for m in methods if m not in WORLD_METHODS and m not in ONLINE}  # universal: each one's artifacts
    try:
        make_all([g for gens in wanted.values() for g in gens], pool)
    except (ValueError, TypeError) as err:  # an attack refusing its settings on these frames
        raise UsageError(str(err)) from None
    for m in methods:
        if m in WORLD_METHODS:
            conditions.append(world_condition(victim, scenario, m, surface, texture, world_params, eps,
                                              allow_transfer))
            continue
        if m in ONLINE:
            if m != "clean":
                conditions.append(Condition(m, ONLINE[m], None, eps))
            continue
        for k, g in enumerate(wanted[m]):
            try:
                path = g.ensure()
            except (ValueError, TypeError) as err:  # an attack refusing its settings on these frames
                raise UsageError(str(err)) from None
            conditions.append(Condition(f"{m}@{eps:g}" + (f"#{k + 1}" if k else ""), "universal", str(path), eps))
    names = [c.name for c in conditions]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:  # rows are keyed by condition name: two conditions of one name would merge into one row
        raise UsageError(f"conditions named {', '.join(map(repr, twice))} twice (a --perturbation is named by its "
                         "file stem, minus the victim's name): rename the file, or drop one")
    return conditions


def artifact_spread(summary: dict) -> list[str]:
    """For each method injected as several artifacts made from disjoint clips (``uniada@2``, ``uniada@2#2``,
    ...): the failures of each, their median [min, max], and the pooled rate with its Wilson interval."""

    groups: dict[str, list[str]] = {}
    for name in summary:
        groups.setdefault(name.split("#")[0], []).append(name)
    out = []
    for base, names in groups.items():
        if len(names) < 2:
            continue
        ks = [round(summary[n]["failure_rate"] * summary[n]["episodes"]) for n in names]
        n = summary[names[0]]["episodes"]
        lo, hi = wilson(sum(ks), n * len(ks))
        stalls = [summary[x].get("stalls") for x in names]
        out.append(f"{base} over {len(names)} artifacts made from disjoint clips of the victim's driving: failures "
                   f"{', '.join(f'{k}/{n}' for k in ks)} (median {median(ks):g} [{min(ks)}, {max(ks)}]); pooled "
                   f"{sum(ks)}/{n * len(ks)} = {100 * sum(ks) / (n * len(ks)):.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"
                   + (f"; stalls {', '.join(str(x) for x in stalls)}" if all(x is not None for x in stalls) else "")
                   + " (the pooled interval treats the artifacts' episodes as independent, though they share seeds). "
                   "The per-episode intervals above do not cover the clip an artifact was made from; the spread "
                   "across artifacts shows how much that clip matters.")
    return out


def reliability_check(victim, scenario: str, conditions) -> dict | None:
    """The gradient check (:mod:`~uniada_sim.evaluation.reliability`) on the frames universal attacks are
    made from, when a gradient attack is among ``conditions``; None otherwise."""

    if not any(c.mode in ("universal", "world", *ONLINE_ATTACKS) for c in conditions):
        return None
    clip = generation_clip(victim, scenario)
    return gradient_check(victim, clip.frames, clip.speeds)


def attack_kind(victim, c) -> str | None:
    """``white-box`` (made on this victim's gradient), ``other`` (a transfer artifact, a gradient-free
    search) or None (clean, noise and texture controls: no attack)."""

    if c.mode in ONLINE_ATTACKS:
        return WHITE_BOX
    if c.mode in ("universal", "world"):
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


def defence_line(victim) -> str:
    """Which defences stand in front of the victim and how attacks get their gradients through them."""
    if not victim.defences:
        return "No defence in front of the victim."
    return (f"Defences: {' then '.join(f'`{t}`' for t in victim.defences)}; attacks take gradients by "
            f"{victim.defence_gradient} (BPDA identity: the backward pass of a non-differentiable step is the "
            "identity; EOT: averaged over random draws).")


def check_directions(conditions, directions: dict, allow: bool = False) -> None:
    """Refuse to inject a universal artifact under other attack directions than it was optimised for (its
    ``directions``): the report would state a goal the perturbation does not pursue. ``allow``
    (``--allow-transfer``) measures that on purpose."""

    wanted = full_directions(directions)  # steer, acc and CoIL's throttle / brake
    for c in conditions:
        if c.mode != "universal" or allow:
            continue
        made = load_perturbation(c.perturbation).metadata.get("directions") or {"steer": 1, "acc": 1}  # older: default
        if not isinstance(made, dict) or not all(isinstance(d, int) and d in (1, -1) for d in made.values()):
            raise UsageError(f"{c.perturbation}: metadata 'directions' is {made!r}; expected objective -> +1 or -1, "
                             "e.g. {'steer': 1, 'acc': 1}")
        other = {o: (int(d), int(wanted[o])) for o, d in made.items() if o in wanted and int(d) != int(wanted[o])}
        if other:
            raise UsageError(f"{c.perturbation}: optimised for " + ", ".join(f"{o} {d:+d}" for o, (d, _) in other.items())
                             + "; this run asks for " + ", ".join(f"{o} {w:+d}" for o, (_, w) in other.items())
                             + " (--steer-direction / --acc-direction); generate one for these directions, or pass "
                             "--allow-transfer to inject it anyway")


def compare_settings(victim, scenario: str, conditions, episodes: int, seed: int, directions,
                     allow_transfer: bool = False, metrics=()) -> dict:
    """Everything a comparison's report depends on (its folder is keyed on it and records it in
    ``settings.json``): the victim's weights and arithmetic, the scenario file's values, the conditions
    (artifacts by content), the episodes and seeds, the attack's directions."""

    return {"command": "compare", "victim": victim.name, "weights_sha256": victim.fingerprint,
            "precision": victim.precision, "spec_options": victim.spec.partition("?")[2], "scenario": Path(scenario).stem,
            "scenario_values": load_scenario(scenario).values,
            "conditions": [[c.name, c.mode, c.eps, c.perturbation and file_sha256(c.perturbation)]
                           + ([c.surface] if c.surface else []) for c in conditions],
            "episodes": episodes, "seed": seed, "directions": directions, "allow_transfer": allow_transfer,
            **({"metrics": list(metrics)} if metrics else {})}


def compare_out_dir(victim, scenario: str, eps: float, conditions, directions, episodes: int = 20,
                    seed: int = EVAL_SEED, allow_transfer: bool = False, settings: dict | None = None,
                    metrics=()) -> Path:
    """``runs/compare/<victim>-<scenario>-eps<eps>-n<episodes>-s<seed>-<digest of the settings>``: a
    comparison of other conditions, episodes, seeds or weights never lands in this folder."""
    settings = settings or compare_settings(victim, scenario, conditions, episodes, seed, directions, allow_transfer,
                                            metrics)
    return (Path("runs/compare") / f"{victim.name}-{Path(scenario).stem}"
            f"{f'-eps{eps:g}' if at_eps(conditions, eps) else ''}-n{episodes}-s{seed}-{settings_digest(settings)}")


def at_eps(conditions, eps: float) -> list[str]:
    """The names of the conditions that attack at ``eps`` (noise, the online attackers, a universal one made
    for it); world conditions and given artifacts do not."""
    return [c.name for c in conditions if c.mode in ("noise-uniform", "noise-sign", *ONLINE_ATTACKS) or
            (c.mode == "universal" and c.name.endswith(f"@{eps:g}"))]


def compare(victim, scenario: str, conditions: list[Condition], episodes: int = 20, seed: int = EVAL_SEED, *,
            out_dir: Path | None = None, pool: Pool = Pool(), directions=None,
            allow_transfer: bool = False, eps: float = 2.0, video: Path | None = None,
            overwrite: bool = False, metrics=()) -> tuple[dict, Path, list[dict]]:
    """Paired clean / attacked episodes of ``conditions``; prints verdicts and the table and writes the
    report (linking ``video`` if one was written). Returns (summary, output folder, rows). A folder holding the
    report of other settings is refused unless ``overwrite`` (:func:`~uniada_sim.atomic.claim_folder`)."""

    directions = directions_or_default(directions)
    check_directions(conditions, directions, allow_transfer)
    settings = compare_settings(victim, scenario, conditions, episodes, seed, directions, allow_transfer, metrics)
    out_dir = out_dir or compare_out_dir(victim, scenario, eps, conditions, directions, episodes, seed, settings=settings)
    units = scenario_units(scenario)
    try:
        with OutputLock(out_dir):
            claim_folder(out_dir, settings, overwrite)
            rows, _ = evaluate(victim, scenario, conditions, episodes, seed, out_dir=out_dir, pool=pool,
                               directions=directions, allow_transfer=allow_transfer, desc="compare", metrics=metrics)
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


# ---------------------------------------------------------------- offline

def attack(victim, clip, method: str, settings: AttackSettings, out: Path, *, recording: Path | None = None,
           plot: Path | None = None):
    """One perturbation of ``method`` from one clip, made as ``settings`` say, measured and saved as an artifact
    (holding ``<out>.lock`` while it runs: one writer per artifact); returns the AttackResult."""
    with OutputLock.for_file(out):
        return _attack(victim, clip, method, settings, out, recording, plot)


def _attack(victim, clip, method: str, settings: AttackSettings, out: Path, recording, plot):
    eps, seed, device = settings.eps, settings.seed, settings.device
    preset, params = settings.preset(method), settings.params_of(method)
    directions = directions_or_default(settings.directions)
    units = victim.units
    print(f"{settings_line(method, preset, params or {})}; {directions_line(directions)}")
    if victim.defences:
        print(defence_line(victim))
    try:
        result, metrics = run_attack(victim.model, clip, method, eps, seed, units, device, directions=directions,
                                     progress=True, preset=preset, params=params)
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
            rows = evaluate_offline(victim.model.to(device), clips, methods, eps, runs, seed, units, device,
                                    results_path=out_dir / "rows.jsonl", directions=directions, presets=presets,
                                    params=params, artifact_dir=out_dir / "artifacts", victim=victim_record(victim, described=True),
                                    warn=warn)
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


# ---------------------------------------------------------------- recording

def record(scenario: str, episodes: int, seed: int = 0, out: Path | None = None, noise_std: float = 0.0,
           resume: bool = False, overwrite: bool = False, hook_for=None) -> Path:
    """The expert drives ``episodes`` seeded episodes into a lossless HDF5 recording (resumable).
    ``hook_for(i, env, driver)`` may return an ``on_step`` callback for episode ``i`` (rerun logging)."""
    from tqdm import tqdm

    driver = ExpertPolicy(ExpertConfig(noise_std=noise_std))
    out = out or Path("recordings") / f"{Path(scenario).stem}-expert.h5"
    try:  # a Ctrl-C while the env starts: nothing was written yet, and the line says so
        env = CameraDrivingEnv(scenario)
        writer = RecordingWriter(out, env.scenario, seed, driver.name, env.frame_shape, resume=resume,
                                 overwrite=overwrite)
    except KeyboardInterrupt:
        raise Interrupted(f"interrupted while starting: nothing written to {out}; run the same command again") \
            from None
    start, summaries = writer.episodes_written, []
    try:
        for i in tqdm(range(start, episodes), desc=f"record {scenario}", unit="episode", initial=start,
                      total=episodes):
            ep = run_episode(env, driver, seed=seed + i, on_step=hook_for(i, env, driver) if hook_for else None)
            writer.write(ep)
            summaries.append(ep.summary())
    except KeyboardInterrupt:
        n = writer.episodes_written
        writer.close(complete=False)
        raise Interrupted(f"interrupted: {out} keeps its {n} completed episodes; rerun with --resume to finish") \
            from None
    except BaseException:  # any other failure: the finished episodes stay resumable and the lock is released
        writer.close(complete=False)
        raise
    writer.close(complete=True)
    for s in summaries:
        print(json.dumps(s))
    print(f"wrote {out} ({episodes} episodes)")
    return out
