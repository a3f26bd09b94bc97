"""Condition names to conditions: the artifacts each needs found or made (UniAda and its family, uniada-cl,
world textures), the online attacks and controls, each checked against the victim before any episode."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
import json

from uniada_sim.attacks import ATTACKS, clips
from uniada_sim.attacks.base import full_directions
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.errors import UsageError
from uniada_sim.errors import warn
from uniada_sim.evaluation.conditions import ONLINE, WORLD_MODES, Condition, ConditionName, named_twice
from uniada_sim.evaluation.online import check_artifact
from uniada_sim.evaluation.seeds import check_disjoint_seeds
from uniada_sim.generation.generate import Generation, make_all, reserved_seeds
from uniada_sim.generation.oracle import ensure_oracle
from uniada_sim.generation.world import (DEFAULT_LINES, DEFAULT_SURFACE, LINES_SEED, ensure_texture, search_lines,
                                         world_reserved_seeds)
from uniada_sim.sim.config import check_surface_budget, load_scenario, parse_surface_option
from uniada_sim.storage.artifact import load_perturbation
from uniada_sim.storage.texture import load_texture
from uniada_sim.workers import Pool


#: the world methods compare accepts: the modes, and the black-box painted-lines search
WORLD_METHODS = (*WORLD_MODES, "lines-search")



def world_condition(victim, scenario: str, mode: str, surface: dict | None, texture, world_params, eps: float,
                    allow_transfer: bool = False, seeds: list[int] | None = None):
    """The condition of a world mode: ``world`` injects ``texture`` (a world-texture file) or the texture
    optimised now on ``surface`` (:func:`~uniada_sim.generation.world.ensure_texture`); the controls paint
    the same surface random or grey; ``world-oracle`` fits a texture on each of the evaluation ``seeds``
    (:func:`~uniada_sim.generation.oracle.ensure_oracle`) on the same surface as ``world``."""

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
    if mode == "world-oracle":
        if not seeds:
            raise UsageError("--conditions world-oracle: fits a texture on each evaluation seed; give --seed and "
                             "--episodes")
        try:
            found = ensure_oracle(victim, scenario, surface, world_params, list(seeds))
        except (ValueError, TypeError) as err:  # the attack refusing its settings
            raise UsageError(str(err)) from None
        return Condition("world-oracle", "world-oracle", str(found), eps, surface=text)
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
                                              allow_transfer, range(seed or 0, (seed or 0) + (episodes or 0))))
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
            conditions.append(Condition(str(ConditionName(m, eps, k + 1)), "universal", str(path), eps))
    shown = [c.surface for c in conditions if c.mode in WORLD_MODES]
    if shown:  # clean drives past an invisible copy of the first world surface: the same E2E-LD window
        conditions[0] = replace(conditions[0], surface=shown[0])
    names = [c.name for c in conditions]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:  # rows are keyed by condition name: two conditions of one name would merge into one row
        raise UsageError(f"conditions named {', '.join(map(repr, twice))} twice (a --perturbation is named by its "
                         "file stem, minus the victim's name): rename the file, or drop one")
    return conditions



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
