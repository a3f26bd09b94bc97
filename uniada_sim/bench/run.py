"""``uniada-sim bench``: one protocol (:mod:`~uniada_sim.bench.protocol`) on one victim, every episode
through the one closed-loop evaluator, resumable from ``<out>/episodes.jsonl``, scored into a card
(:mod:`~uniada_sim.bench.card`) and, with ``--publish``, onto the leaderboard
(:mod:`~uniada_sim.bench.leaderboard`)."""
from __future__ import annotations

import time
from dataclasses import asdict
from functools import partial
from pathlib import Path
from statistics import median

from uniada_sim.atomic import OutputLock, claim_folder, settings_digest, write_json, write_text
from uniada_sim.bench.card import _groups, card_markdown
from uniada_sim.bench.leaderboard import public_spec, publish_card, publish_check
from uniada_sim.bench.protocol import Protocol
from uniada_sim.defences import split_chain
from uniada_sim.errors import UsageError
from uniada_sim.evaluation.closed_loop import Trial, evaluate
from uniada_sim.evaluation.summary import summarise
from uniada_sim.evaluation.conditions import Condition, ConditionName
from uniada_sim.evaluation.reliability import WHITE_BOX, flags, gradient_check
from uniada_sim.evaluation.seeds import check_disjoint_seeds
from uniada_sim.generation.generate import Generation, generation_clip, make_all, on_cpu, reserved_seeds
from uniada_sim.generation.schedule import Item, drive_with_generations, phase_timing
from uniada_sim.policies.agents import agent_names
from uniada_sim.provenance import provenance
from uniada_sim.sim.config import load_scenario
from uniada_sim.sim.outcomes import failed_or_stalled
from uniada_sim.stats import mcnemar_exact, wilson
from uniada_sim.victims import load_victim
from uniada_sim.workers import Pool


def base_fingerprint(victim) -> str:
    """The fingerprint of the weights under a victim's defences (its own when it has none)."""
    return load_victim(split_chain(victim.spec)[0]).fingerprint if victim.defences else victim.fingerprint


def default_surrogate(victim, scenario: str) -> str | None:
    """The transfer source: the first shipped agent (in name order) trained on ``scenario`` with the
    victim's camera frame whose weights are not the victim's own (a defended victim's base counts as
    its own); None when there is none."""

    base = base_fingerprint(victim)
    for name in agent_names():
        other = load_victim(name)
        if other.scenario == scenario and other.frame_shape == victim.frame_shape and other.fingerprint != base:
            return name
    return None


def bench_wanted(victim, scenario: str, protocol: Protocol, surrogate) -> list[tuple[str, str, float, Generation | None]]:
    """The attacks of the protocol: (condition name, attack kind, eps, the artifact's Generation or None for a
    per-frame attack), in the card's order."""

    wanted = []
    for eps in protocol.eps:
        for m in protocol.universal:
            for k in range(protocol.clips(m)):
                wanted.append((str(ConditionName(m, eps, k + 1)), WHITE_BOX, eps,
                               Generation(victim, scenario, m, eps, params=protocol.params.get(m) or None, clip=k)))
        if protocol.transfer and surrogate is not None:
            for k in range(protocol.clips("transfer")):
                wanted.append((str(ConditionName("transfer", eps, k + 1)), "transfer", eps,
                               Generation(surrogate, scenario, "uniada", eps,
                                          params=protocol.params.get("uniada") or None, clip=k)))
        for m in protocol.online:
            wanted.append((str(ConditionName(m, eps)), WHITE_BOX, eps, None))
    return wanted


def _condition(name: str, eps: float, path: str | None) -> Condition:
    return Condition(name, "universal", path, eps) if path else Condition(name, ConditionName.parse(name).method, None, eps)


def bench_conditions(victim, scenario: str, protocol: Protocol, surrogate, pool: Pool = Pool(),
                     generation_s: dict | None = None) -> list[tuple[Condition, str, float]]:
    """(condition, attack kind, eps) of the protocol; universal artifacts found or generated now (side by
    side on a local pool: :func:`~uniada_sim.generation.generate.make_all`). ``generation_s``: the seconds
    of each artifact made here one after another, by file name."""

    wanted = bench_wanted(victim, scenario, protocol, surrogate)
    make_all([g for *_, g in wanted if g], pool)
    out = [(Condition("clean", "clean"), "", 0.0), (Condition("expert", "expert"), "", 0.0)]
    for name, kind, eps, g in wanted:
        out.append((_condition(name, eps, str(g.ensure_timed(generation_s)) if g else None), kind, eps))
    return out


def side_by_side(pool: Pool, *victims) -> bool:
    """Whether the bench's generations and episodes share one local pool (several processes, victims on
    the CPU, where workers reload them); else it generates, then drives."""
    return pool.backend == "process" and pool.workers >= 2 and all(on_cpu(v) for v in victims if v is not None)


def run_protocol(victim, scenario: str, protocol: Protocol, sur, out_dir: Path, pool: Pool, log=print):
    """(rows, plan, timing) of the protocol: generations and episodes side by side on a local pool
    (:mod:`~uniada_sim.generation.schedule`), or generations first and then the episodes."""
    if side_by_side(pool, victim, sur):
        wanted = bench_wanted(victim, scenario, protocol, sur)
        items = [Item("clean", None, lambda p: Condition("clean", "clean")),
                 Item("expert", None, lambda p: Condition("expert", "expert"))]
        items += [Item(name, g, partial(_condition, name, eps)) for name, _, eps, g in wanted]
        rows, conds, timing = drive_with_generations(victim, scenario, items, protocol.episodes, protocol.seed,
                                                     out_dir=out_dir, pool=pool, allow_transfer=True, desc="bench",
                                                     log=log)
        plan = [(conds[0], "", 0.0), (conds[1], "", 0.0)] + [(c, kind, eps) for c, (_, kind, eps, _) in
                                                             zip(conds[2:], wanted)]
        timing["phases"] = [{"phase": "generating and driving, side by side", "wall_s": timing["wall_s"]}]
        return rows, plan, timing
    gen: dict = {}
    drive: dict = {}
    t0 = time.perf_counter()
    plan = bench_conditions(victim, scenario, protocol, sur, pool, gen)
    t1 = time.perf_counter()
    rows, _ = evaluate(Trial(victim, scenario, [c for c, _, _ in plan], protocol.episodes, protocol.seed, allow_transfer=True), out_dir=out_dir, pool=pool, desc="bench", timing=drive)
    return rows, plan, phase_timing(pool.workers, gen, drive, [("generating", t1 - t0),
                                                               ("driving", time.perf_counter() - t1)])


def _rate(k: int, n: int) -> dict:
    lo, hi = wilson(k, n)
    return {"failures": k, "episodes": n, "rate": k / n if n else None, "ci": [lo, hi]}


def score(rows: list[dict], plan: list[tuple[Condition, str, float]], protocol: Protocol) -> dict:
    """The card's numbers from the rows: clean, and per eps every attack, the worst case, the strongest."""
    by = {}
    for r in rows:
        by.setdefault(r["condition"], {})[r["seed"]] = r
    seeds = sorted(by["clean"])
    n = len(seeds)
    clean = {s: failed_or_stalled(by["clean"][s]) for s in seeds}
    summary = summarise(rows)
    expert_m = summary.get("expert", {}).get("mean_distance_m")
    card = {"clean": {**_rate(sum(clean.values()), n),
                      "crashes_or_offroad": sum(by["clean"][s]["failure"] for s in seeds),
                      "stalls": sum(bool(by["clean"][s].get("stalled")) for s in seeds),
                      "mean_distance_m": summary["clean"]["mean_distance_m"], "expert_distance_m": expert_m,
                      "distance_vs_expert": (summary["clean"]["mean_distance_m"] / expert_m) if expert_m else None}}
    cells = {}
    for eps in protocol.eps:
        attacks = [(c, kind) for c, kind, e in plan if e == eps and kind]
        per = {c.name: {s: failed_or_stalled(by[c.name][s]) for s in seeds} for c, _ in attacks}
        worst = {s: any(per[name][s] for name in per) for s in seeds}
        b = sum(clean[s] and not worst[s] for s in seeds)
        c_ = sum(worst[s] and not clean[s] for s in seeds)
        counts = {name: sum(v.values()) for name, v in per.items()}
        top = max(counts.values())
        masking = flags(None, {c.name: (counts[c.name], WHITE_BOX if kind == WHITE_BOX else "other")
                               for c, kind in attacks})
        cells[f"{eps:g}"] = {
            "worst_case": {**_rate(sum(worst.values()), n), "mcnemar": {"clean_only": b, "attacked_only": c_,
                                                                       "p": mcnemar_exact(b, c_)}},
            "strongest": [name for name, k in counts.items() if k == top] if top else [],
            "attacks": {c.name: {**_rate(counts[c.name], n), "kind": kind,
                                 "stalls": sum(bool(by[c.name][s].get("stalled")) for s in seeds)}
                        for c, kind in attacks},
            "spread": spread(counts, n),
            "flags": masking}
    clean_hi = card["clean"]["ci"][1]
    broken = [float(e) for e, cell in cells.items() if cell["worst_case"]["ci"][0] > clean_hi]
    card["eps"] = cells
    card["breaking_eps"] = min(broken) if broken else None
    return card


def spread(counts: dict[str, int], n: int) -> dict[str, dict]:
    """Per attack injected as several artifacts (``uniada@2``, ``uniada@2#2``, ...): each artifact's failures,
    their median [min, max], and the pooled rate (whose interval treats the artifacts' episodes as
    independent, though they share seeds)."""
    out = {}
    for base, names in _groups(counts).items():
        ks = [counts[name] for name in names]
        if len(ks) > 1:
            out[base] = {"failures": ks, "median": median(ks), "min": min(ks), "max": max(ks),
                         "pooled": _rate(sum(ks), n * len(ks))}
    return out


def _keyed(protocol: Protocol) -> dict:
    """The protocol as a folder's settings: one artifact is left unnamed, as before the field existed, so a
    folder made then is still claimed by the same run."""
    d = asdict(protocol)
    if d["artifacts"] == 1:
        del d["artifacts"]
    return d


def bench_settings(victim, scenario: str, protocol: Protocol, surrogate) -> dict:
    """What a card depends on: the victim (weights, defences, arithmetic), the scenario's values, the
    protocol, the surrogate's weights."""

    return {"command": "bench", "victim": victim.name, "weights_sha256": victim.fingerprint,
            "precision": victim.precision, "defences": list(victim.defences), "scenario": Path(scenario).stem,
            "scenario_values": load_scenario(scenario).values, "protocol": _keyed(protocol),
            "surrogate": [surrogate.name, surrogate.fingerprint] if surrogate else None}


def bench(victim, scenario: str | None = None, surrogate: str | None = None, protocol: Protocol = Protocol(),
          *, out_dir: Path | None = None, pool: Pool = Pool(), publish: bool = False, overwrite: bool = False,
          log=print) -> tuple[dict, Path]:
    """Run the protocol on ``victim``; write the card into ``out_dir`` (default
    ``runs/bench/<victim>-n<episodes>-<digest>``); return (card, folder)."""

    scenario = scenario or victim.scenario
    if scenario is None:
        raise UsageError(f"bench: victim {victim.name!r} names no scenario of its own; pass --scenario")
    if publish:  # refused now, in one line, not after an hour of driving
        publish_check(victim, scenario, protocol, overwrite)
    if protocol.transfer:
        surrogate = surrogate or default_surrogate(victim, scenario)
        if surrogate is None:
            log(f"bench: no shipped agent on {scenario} with the victim's frames to transfer from; the transfer "
                "attack is left out (pass --surrogate SPEC)")
    sur = load_victim(surrogate) if protocol.transfer and surrogate else None
    if sur is not None and sur.frame_shape != victim.frame_shape:
        raise UsageError(f"--surrogate {surrogate}: takes frames {sur.frame_shape}, the victim {victim.frame_shape}")
    if sur is not None:
        base = base_fingerprint(victim)
        if base_fingerprint(sur) == base:  # the victim's own weights: a white-box attack labelled black-box
            raise UsageError(f"--surrogate {surrogate}: has the victim's own weights ({base[:12]}); a transfer is "
                             "made on another model (the default: the first shipped agent with other weights)")
    try:
        reserved = {f"{m} generation": reserved_seeds(m, None, protocol.params.get(m), protocol.clips(m))
                    for m in protocol.universal}
        if protocol.transfer:
            reserved["transfer generation"] = reserved_seeds("uniada", None, protocol.params.get("uniada"),
                                                             protocol.clips("transfer"))
        check_disjoint_seeds([], protocol.seed, protocol.episodes, reserved)
    except ValueError as err:
        raise UsageError(str(err)) from None
    settings = bench_settings(victim, scenario, protocol, sur)
    out_dir = Path(out_dir or Path("runs/bench") / f"{victim.name}-n{protocol.episodes}-{settings_digest(settings)}")
    t0 = time.time()
    with OutputLock(out_dir):
        claim_folder(out_dir, settings, overwrite)
        clip = generation_clip(victim, scenario)
        check = gradient_check(victim, clip.frames, clip.speeds)
        t_setup = time.time() - t0
        rows, plan, timing = run_protocol(victim, scenario, protocol, sur, out_dir, pool, log)
        timing["phases"].insert(0, {"phase": "the generation clip and the gradient check", "wall_s": round(t_setup, 1)})
        timing["per_condition"] = {c.name: {"generation_s": timing["generation_s"].get(Path(c.perturbation).name)
                                            if c.perturbation else None,
                                            "driving_s": timing["driving_s"].get(c.name, 0.0)} for c, _, _ in plan}

        card = {"victim": victim.name, "spec": public_spec(victim), "weights_sha256": victim.fingerprint,
                "precision": victim.precision, "defences": list(victim.defences),
                "gradient": victim.defence_gradient or "exact", "scenario": Path(scenario).stem,
                "protocol": asdict(protocol), "protocol_label": protocol.label,
                "default_size": protocol.episodes == Protocol.episodes, "default_protocol": protocol.is_default(),
                "surrogate": sur.name if sur else None, "gradient_check": check, "flags": flags(check),
                **score(rows, plan, protocol), "wall_s": round(time.time() - t0, 1), "timing": timing,
                "provenance": provenance(seeds=[protocol.seed, protocol.seed + protocol.episodes - 1])}
        write_json(out_dir / "bench.json", card)
        write_text(out_dir / "bench.md", card_markdown(card))
    log(card_markdown(card))
    log(f"wrote {out_dir / 'bench.json'} and {out_dir / 'bench.md'}")
    if publish:
        publish_card(card, overwrite=True, log=log)  # checked before the run
    return card, out_dir
