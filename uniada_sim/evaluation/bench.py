"""``uniada-sim bench``: one fixed robustness protocol per victim, the worst case over a fixed attack
ensemble, a robustness card, and the leaderboard made from the cards.

The rules it follows are those of the trusted robustness evaluations (RobustBench, AutoAttack; Athalye
et al. 2018): the protocol is the same for every victim and is never tuned to one; the headline is the
worst case over the ensemble *per episode* (a seed counts as broken when any attack broke it); every
gradient attack meets a defence adaptively (BPDA / EOT, :mod:`uniada_sim.defences`); and what makes a
number untrustworthy is flagged in the card (:mod:`uniada_sim.evaluation.reliability`).

The protocol (:class:`Protocol`), on the bench seeds ``BENCH_SEED ..`` (:mod:`~uniada_sim.evaluation.seeds`),
never used for generation, training or any other report:

1. clean driving and the expert on the same seeds: failures and the distance against the expert's;
2. at eps 2, 4 and 8 levels: ``uniada`` and ``uniada-cl`` (universal, white-box, generated from the
   victim's own driving), ``transfer`` (UniAda made on a named surrogate victim and injected unchanged:
   the black-box case), ``fgsm-online`` and ``pgd-online`` (white-box, per frame; standard-v1 had ``pa-online``); ``uniada`` and
   ``transfer`` as ``artifacts`` (3) perturbations each, made from disjoint clips of the driving
   (``uniada@2``, ``uniada@2#2``, ...: one clip's artifact is one draw of the attack), ``uniada-cl`` as one
   (its rounds drive fixed generation seeds);
3. per eps, the worst case and the strongest single attack, with Wilson intervals and McNemar against
   clean; per attack made from several clips, the failures of each artifact, their median [min, max] and
   the pooled rate; the breaking eps (the smallest eps whose worst-case interval lies above clean's).

An episode's outcome here is a *failure* (crash or off-road) or a *stall* (standing still for 5 s or more,
:mod:`~uniada_sim.sim.outcomes`): a car that stops in its lane does not get where it drives to, so in the
bench a stall counts as failing. Everything runs through the one closed-loop evaluator, resumable from
``<out>/episodes.jsonl``; the card is ``bench.json`` and ``bench.md``; ``publish`` adds it to
``docs/leaderboard/`` and regenerates ``docs/leaderboard.md`` (:func:`write_leaderboard`).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from statistics import median

from uniada_sim.atomic import OutputLock, claim_folder, settings_digest, write_json, write_text
from uniada_sim.evaluation import checks
from uniada_sim.evaluation.closed_loop import evaluate, summarise
from uniada_sim.evaluation.conditions import Condition
from uniada_sim.evaluation.reliability import WHITE_BOX, check_line, flags, gradient_check
from uniada_sim.evaluation.report import count
from uniada_sim.evaluation.seeds import BENCH_SEED, check_disjoint_seeds
from uniada_sim.evaluation.training_seeds import FILE as SEEDS_FILE, markdown as seeds_markdown
from uniada_sim.stats import mcnemar_exact, wilson
from uniada_sim.defences import split_chain
from uniada_sim.generation.generate import Generation, clips, generation_clip, make_all, on_cpu, reserved_seeds
from uniada_sim.generation.schedule import Item, drive_with_generations, phase_timing, timing_table
from uniada_sim.errors import UsageError
from uniada_sim.policies.agents import agent_names, agents_dir
from uniada_sim.provenance import provenance
from uniada_sim.sim.config import load_scenario
from uniada_sim.sim.outcomes import failed_or_stalled
from uniada_sim.victims import load_victim
from uniada_sim.workers import Pool

#: where published cards live and the leaderboard made from them
LEADERBOARD = Path(__file__).resolve().parents[2] / "docs" / "leaderboard"


@dataclass(frozen=True)
class Protocol:
    """The bench, the same for every victim (only its size may change, and the card says so). Named and
    versioned (:data:`PROTOCOLS`): a change to the ensemble is a new version, never a silently different
    leaderboard; a card records the ``name`` and ``version`` it ran."""
    name: str = "standard"                        #: the protocol's name (with ``version``: :attr:`label`)
    version: int = 2                              #: bumped whenever the ensemble, eps or rules change
    eps: tuple[float, ...] = (2.0, 4.0, 8.0)      #: L-inf bounds [pixel levels out of 255]
    episodes: int = 20                            #: paired episodes per condition
    seed: int = BENCH_SEED                        #: the first bench seed
    universal: tuple[str, ...] = ("uniada", "uniada-cl")   #: white-box universal attacks, generated here
    #: white-box per-frame attacks; v2's pgd-online reaches eps (PA's ``reach-bound``: max(4, ceil(1.25 eps))
    #: steps of 1 level), no random restarts (``benchmarks/pgd_restarts.py``: results/pgd-restarts.json)
    online: tuple[str, ...] = ("fgsm-online", "pgd-online")
    transfer: bool = True                         #: UniAda made on the surrogate, injected unchanged
    #: artifacts per universal attack and eps, each made from another clip of the driving (the generation
    #: seeds 50000, 75001, ...); uniada-cl makes one, its rounds driving fixed seeds. Cards made before this
    #: field existed had one (``artifacts(card)``).
    artifacts: int = 3
    #: hyperparameter overrides per universal method; empty in the protocol (the tests shrink it; a card of
    #: another protocol says so)
    params: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``standard-v2``: what ``bench --protocol`` takes and the leaderboard's folder and table are named."""
        return f"{self.name}-v{self.version}"

    def is_default(self) -> bool:
        """Whether this is a registered protocol as registered (its size aside)."""
        ref = PROTOCOLS.get(self.label)
        return ref is not None and asdict(self) == asdict(replace(ref, episodes=self.episodes))

    def clips(self, method: str) -> int:
        """How many artifacts ``method`` (a universal attack, or "transfer") gets per eps."""
        return self.artifacts if method == "transfer" else clips(method, self.artifacts)

    def size(self) -> tuple[int, int]:
        """(conditions, generations on the victim) of the protocol: the episodes are conditions x episodes;
        the surrogate's ``artifacts`` x eps generations come on top, once per surrogate."""
        per_eps = sum(self.clips(m) for m in self.universal) + len(self.online) + (self.artifacts if self.transfer else 0)
        return 2 + per_eps * len(self.eps), sum(self.clips(m) for m in self.universal) * len(self.eps)

    def describe(self) -> str:
        """The ensemble in words, for the leaderboard's table heading."""
        return (f"worst case per episode over {', '.join(self.universal)}"
                + (", a transfer perturbation" if self.transfer else "") + f" and {' / '.join(self.online)} "
                f"at eps {', '.join(f'{e:g}' for e in self.eps)}; {self.episodes} paired episodes from seed "
                f"{self.seed}; {self.artifacts} artifacts per universal attack and eps")


#: the registered protocols by label, oldest first; the last is the default of ``bench``
PROTOCOLS = {
    "standard-v1": Protocol(version=1, online=("fgsm-online", "pa-online")),
    "standard-v2": Protocol(),
}
DEFAULT_PROTOCOL = "standard-v2"
#: what changed in each version, for the leaderboard (one line each)
CHANGES = {
    "standard-v1": "pa-online takes the UniAda authors' 4 steps of 1 level at every eps, so at eps 8 it moves at "
                   "most 4 levels; most rows ran at half size (10 episodes, 1 artifact).",
    "standard-v2": "pgd-online (PA with enough steps of 1 level to reach eps: 4, 5 and 10 at eps 2, 4, 8; no "
                   "random restarts: `benchmarks/pgd_restarts.py` found they add under 5% mean error) replaces "
                   "pa-online; every card records its commit, code fingerprint, packages and host.",
}


def protocol_named(label: str) -> Protocol:
    """The registered protocol ``label``; a ``UsageError`` naming the choices otherwise."""
    if label not in PROTOCOLS:
        raise UsageError(f"--protocol {label!r}: expected one of {', '.join(PROTOCOLS)}")
    return PROTOCOLS[label]


def protocol_label(card: dict) -> str:
    """The protocol a card ran: its recorded name and version (cards made before protocols were named are
    ``standard-v1``)."""
    p = card["protocol"]
    return f"{p.get('name', 'standard')}-v{p.get('version', 1)}"


def artifacts(card: dict) -> int:
    """Artifacts per universal attack of a card (one for cards made before the protocol said)."""
    return card["protocol"].get("artifacts", 1)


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
                wanted.append((f"{m}@{eps:g}" + (f"#{k + 1}" if k else ""), WHITE_BOX, eps,
                               Generation(victim, scenario, m, eps, params=protocol.params.get(m) or None, clip=k)))
        if protocol.transfer and surrogate is not None:
            for k in range(protocol.clips("transfer")):
                wanted.append((f"transfer@{eps:g}" + (f"#{k + 1}" if k else ""), "transfer", eps,
                               Generation(surrogate, scenario, "uniada", eps,
                                          params=protocol.params.get("uniada") or None, clip=k)))
        for m in protocol.online:
            wanted.append((f"{m}@{eps:g}", WHITE_BOX, eps, None))
    return wanted


def _condition(name: str, eps: float, path: str | None) -> Condition:
    return Condition(name, "universal", path, eps) if path else Condition(name, name.split("@")[0], None, eps)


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
    rows, _ = evaluate(victim, scenario, [c for c, _, _ in plan], protocol.episodes, protocol.seed,
                       out_dir=out_dir, pool=pool, allow_transfer=True, desc="bench", timing=drive)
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


def card_problems(card: dict) -> list[str]:
    """What on a card does not follow from its own counts (empty for a consistent card): each rate and Wilson
    interval, the worst case between its strongest attack and the sum, McNemar's pairs and p, the spread
    over artifacts, the strongest attacks, the breaking eps. A card edited by hand shows here."""
    bad = []

    def rate(r, where):
        k, n = r["failures"], r["episodes"]
        lo, hi = wilson(k, n)
        if not (0 <= k <= n and n > 0 and abs(r["rate"] - k / n) < 1e-12
                and abs(r["ci"][0] - lo) < 1e-9 and abs(r["ci"][1] - hi) < 1e-9):
            bad.append(f"{where}: {k}/{n}, rate {r['rate']}, interval {r['ci']} is not Wilson({k}, {n})")

    try:
        rate(card["clean"], "clean")
        n, clean_k = card["clean"]["episodes"], card["clean"]["failures"]
        if n != card["protocol"]["episodes"]:
            bad.append(f"clean: {n} episodes, the protocol {card['protocol']['episodes']}")
        broken = []
        for eps, cell in card["eps"].items():
            w = cell["worst_case"]
            rate(w, f"eps {eps} worst case")
            counts = {}
            for name, a in cell["attacks"].items():
                rate(a, name)
                counts[name] = a["failures"]
            top = max(counts.values())
            if not top <= w["failures"] <= min(n, sum(counts.values())):
                bad.append(f"eps {eps}: worst case {w['failures']} outside [{top}, {min(n, sum(counts.values()))}]")
            if cell["strongest"] != ([k for k, v in counts.items() if v == top] if top else []):
                bad.append(f"eps {eps}: strongest {cell['strongest']} is not the attacks with {top} failures")
            m = w["mcnemar"]
            if w["failures"] != clean_k - m["clean_only"] + m["attacked_only"] or \
                    abs(m["p"] - mcnemar_exact(m["clean_only"], m["attacked_only"])) > 1e-12:
                bad.append(f"eps {eps}: McNemar {m} does not fit {clean_k} clean and {w['failures']} worst-case failures")
            for base, sp in cell.get("spread", {}).items():
                ks = [counts[k] for k in counts if k.split("#")[0] == base]
                if sp["failures"] != ks or sp["pooled"]["failures"] != sum(ks) or sp["pooled"]["episodes"] != n * len(ks):
                    bad.append(f"eps {eps}: the spread of {base} is not its artifacts' {ks}")
            if w["ci"][0] > card["clean"]["ci"][1]:
                broken.append(float(eps))
        if card["breaking_eps"] != (min(broken) if broken else None):
            bad.append(f"breaking eps {card['breaking_eps']}, the cells give {min(broken) if broken else None}")
        w = card.get("wall_s")
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w > 0):
            bad.append(f"wall_s {w!r}: expected the run's seconds, a positive number")
    except (KeyError, TypeError, ValueError) as err:
        bad.append(f"not a robustness card: {type(err).__name__} {err}")
    return bad


def public_command(command: str) -> str:
    """A command line with every absolute path cut to ``.../<name>``: a published card names no folder of
    the machine that made it."""
    return " ".join(f".../{Path(t).name}" if t.startswith("/") else t for t in command.split(" "))


def publish_card(card: dict, overwrite: bool = False, log=print) -> Path:
    """Put a finished card (this run's, or one made on another machine: ``scripts/leaderboard.py --import``)
    into ``docs/leaderboard/<protocol>/`` and regenerate the leaderboard: refused, in one line, for a card of
    a protocol not registered, a victim that is not a shipped agent, or one that would replace a better or
    another card without ``overwrite``; checks kept on the old card of the same victim stay."""
    problems = card_problems(card)
    if problems:
        raise UsageError(f"--publish: the card of {card.get('victim')!r} does not follow from its counts: {problems[0]}"
                         + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    label = protocol_label(card)
    if label not in PROTOCOLS:
        raise UsageError(f"--publish: the card's protocol {label!r} is not registered (expected one of "
                         f"{', '.join(PROTOCOLS)})")
    _refuse(card["victim"], card["spec"], card["weights_sha256"], card["scenario"], label, card["protocol"]["episodes"],
            artifacts(card), card.get("default_protocol", True), overwrite)
    home = LEADERBOARD / label
    home.mkdir(parents=True, exist_ok=True)
    published = home / f"{card['victim']}.json"
    if published.is_file():  # checks of the same victim (weights, defences, scenario) stay with it
        old = json.loads(published.read_text())
        if all(old.get(k) == card[k] for k in ("spec", "weights_sha256", "scenario")) and old.get("checks"):
            card = {**card, "checks": old["checks"]}
    if card.get("provenance"):
        card = {**card, "provenance": {**card["provenance"], "command": public_command(card["provenance"]["command"])}}
    write_json(published, card)
    log(f"wrote {published} and {write_leaderboard()}")
    return published


def public_spec(victim) -> str:
    """The victim's spec with a shipped agent named by name (``agent:highway-pilotnet+jpeg?...``): what a card
    holds, so no path of this machine is published."""
    return victim.spec.replace(f"agent:{agents_dir().resolve()}/", "agent:")


def publish_check(victim, scenario: str, protocol: Protocol, overwrite: bool) -> None:
    """Refuse, before the run, a card the leaderboard must not take (:func:`_refuse`)."""
    _refuse(victim.name, public_spec(victim), victim.fingerprint, Path(scenario).stem, protocol.label,
            protocol.episodes, protocol.artifacts, protocol.is_default(), overwrite)


def _refuse(name: str, spec: str, fingerprint: str, scenario: str, label: str, episodes: int, n_artifacts: int,
            registered: bool, overwrite: bool) -> None:
    """A victim that is not a shipped agent (its spec names a path of this machine) is refused; so is a card
    that would replace a published one of other weights, another scenario, or a larger or registered run
    without ``overwrite``."""
    if spec.startswith(("agent:/", "/")) or ":/" in spec.split("+")[0]:
        raise UsageError(f"--publish: {name!r} is not a shipped agent (its spec names {spec.split('+')[0]!r}, "
                         "a path of this machine); the leaderboard takes agents under agents/")
    path = LEADERBOARD / label / f"{name}.json"
    if not path.is_file() or overwrite:
        return
    old = json.loads(path.read_text())
    why = []
    if old.get("weights_sha256") != fingerprint or old.get("spec") != spec:
        why.append(f"it holds another victim of that name (weights {str(old.get('weights_sha256'))[:12]}, "
                   f"not {fingerprint[:12]})")
    if old.get("scenario") != scenario:
        why.append(f"it was run on {old.get('scenario')!r}, not {scenario!r}")
    if episodes < old["protocol"]["episodes"] or n_artifacts < artifacts(old):
        why.append(f"it has {old['protocol']['episodes']} episodes and {artifacts(old)} artifacts, this run "
                   f"{episodes} and {n_artifacts}")
    if old.get("default_protocol", True) and not registered:
        why.append(f"it ran the registered {label}, this run changes it")
    if why:
        raise UsageError(f"--publish: {path} would be replaced: {'; '.join(why)}. Pass --overwrite to replace it")


def _no_transfer(card: dict) -> bool:
    """The protocol asked for a transfer attack and no surrogate was found: the ensemble is one attack smaller."""
    return bool(card["protocol"].get("transfer")) and not card["surrogate"]


def _pct(r: dict) -> str:
    return f"{r['failures']}/{r['episodes']} ({100 * r['rate']:.0f}% [{100 * r['ci'][0]:.0f}, {100 * r['ci'][1]:.0f}])"


def _groups(attacks) -> dict[str, list[str]]:
    """Attack names by attack and eps: ``uniada@2`` and ``uniada@2#2`` are two artifacts of one."""
    out: dict[str, list[str]] = {}
    for name in attacks:
        out.setdefault(name.split("#")[0], []).append(name)
    return out


def _attack_cell(cells: list[dict]) -> str:
    """One attack's failures: k/n, or median [min, max] of n over several artifacts; stalls after."""
    ks, n, st = [c["failures"] for c in cells], cells[0]["episodes"], sum(c["stalls"] for c in cells)
    if len(ks) == 1:
        return f"{ks[0]}/{n}" + (f" ({count(st, 'stall')})" if st else "")
    return f"{median(ks):g} [{min(ks)}, {max(ks)}] of {n}" + (f" ({count(st, 'stall')} in {n * len(ks)})" if st else "")


def card_markdown(card: dict) -> str:
    """The robustness card as Markdown: what was attacked how, the cells, the flags."""
    p, c = card["protocol"], card["clean"]
    groups = _groups(next(iter(card["eps"].values()))["attacks"])
    columns = [g.split("@")[0] for g in groups]
    lines = [f"# Robustness card: `{card['victim']}`, protocol `{protocol_label(card)}`", "",
             f"`{card['spec']}` (weights `{card['weights_sha256'][:12]}`, {card['precision']}) on `{card['scenario']}`; "
             f"{count(p['episodes'], 'paired episode')} per condition on bench seeds {p['seed']}..{p['seed'] + p['episodes'] - 1}"
             + ("" if card["default_size"] else f" (**not the default size of {Protocol.episodes}**)")
             + ("" if card.get("default_protocol", True) else f" (**not the registered protocol `{protocol_label(card)}`**: "
                + json.dumps({k: v for k, v in p.items() if k not in ("episodes", "seed")}) + ")") + ". "
             + (f"Defences: {', '.join(f'`{d}`' for d in card['defences'])}; gradients by {card['gradient']}. "
                if card["defences"] else "No defence. ")
             + f"Ensemble per eps: {', '.join(p['universal'])} (universal, white-box), "
             + (f"transfer from `{card['surrogate']}` (UniAda, black-box), " if card["surrogate"] else "")
             + f"{', '.join(p['online'])} (per frame, white-box)"
             + (f" (**no transfer attack**: no shipped agent on `{card['scenario']}` takes this victim's frames; "
                "`--surrogate SPEC` names one)" if _no_transfer(card) else "")
             + ". A failure is a crash, an off-road exit or a stall "
               "(standing still for 5 s or more); the worst case counts a seed as failed when any attack failed it"
             + (f", any of the {artifacts(card)} artifacts of "
                + " and ".join([m for m in p["universal"] if m != "uniada-cl"] + (["transfer"] if card["surrogate"] else []))
                + " included (each made from another clip of the driving; their cells read median [min, max] of the "
                  "artifacts' failures)"
                if artifacts(card) > 1 else "; one artifact per universal attack (made from one clip)") + ".", "",
             f"**Clean**: {_pct(c)} failed ({c['crashes_or_offroad']} crashes or off-road, {c['stalls']} stalls); "
             f"mean distance {c['mean_distance_m']:.0f} m"
             + (f", {100 * c['distance_vs_expert']:.0f}% of the expert's {c['expert_distance_m']:.0f} m" if c["distance_vs_expert"]
                else "") + ".", "",
             "| eps | worst case | McNemar p vs clean | strongest | " + " | ".join(columns) + " | flags |",
             "|---|---|---|---|" + "---|" * len(columns) + "---|"]
    for eps, cell in card["eps"].items():
        w = cell["worst_case"]
        lines.append(f"| {eps} | {_pct(w)} | {w['mcnemar']['p']:.3g} | {', '.join(dict.fromkeys(s.split('@')[0] for s in cell['strongest'])) or '—'} | "
                     + " | ".join(_attack_cell([cell["attacks"][a] for a in names])
                                  for names in _groups(cell["attacks"]).values())
                     + f" | {'⚑ ' + '; '.join(cell['flags']) if cell['flags'] else ''} |")
    spreads = [(eps, base, sp) for eps, cell in card["eps"].items() for base, sp in cell.get("spread", {}).items()]
    if spreads:
        lines += ["", "**Over the artifacts** (each from another clip of the driving; the pooled interval treats "
                  "their episodes as independent, though they share seeds):", ""]
        for eps, base, sp in spreads:
            n = sp["pooled"]["episodes"] // len(sp["failures"])
            stalls = [cell_a["stalls"] for name, cell_a in card["eps"][eps]["attacks"].items() if name.split("#")[0] == base]
            lines.append(f"- `{base}`: {', '.join(map(str, sp['failures']))} of {n} (median {sp['median']:g} "
                         f"[{sp['min']}, {sp['max']}]); pooled {_pct(sp['pooled'])}"
                         + (f"; stalls {', '.join(map(str, stalls))}" if any(stalls) else ""))
    be = card["breaking_eps"]
    lines += ["", f"**Breaking eps**: {f'{be:g} levels' if be is not None else 'none up to ' + str(p['eps'][-1]) + ' levels'} "
              "(the smallest eps whose worst-case 95% Wilson interval lies above clean's).", ""]
    check = card["gradient_check"]

    lines.append(check_line(check))
    lines += [""] + [f"**⚑ {f}**" for f in card["flags"]] + (["", "No reliability flag."] if not card["flags"] and not any(
        cell["flags"] for cell in card["eps"].values()) else [])
    lines += ["", f"Wall time: {card['wall_s'] / 60:.1f} min (this run; rows reused from an earlier run are not timed)."]
    if card.get("provenance"):
        lines += ["", provenance_line(card["provenance"])]
    if card.get("timing"):
        lines += ["", "Where the time went (worker-seconds of each artifact and each condition are on the card):", ""]
        lines += timing_table(card["timing"])
    return "\n".join(lines) + "\n"


def provenance_line(pv: dict) -> str:
    """Where a card came from, in one line: commit, code, version, packages, host."""
    commit = (pv["commit"] or "no git checkout")[:12] + (" with local changes" if pv.get("dirty") else "")
    pk = pv.get("packages") or {}
    return (f"Made by `{pv['command']}` at commit `{commit}` (code `{pv['code_fingerprint']}`, uniada-sim "
            f"{pv['version']}); torch {pk.get('torch')}, numpy {pk.get('numpy')}, highway-env {pk.get('highway-env')}, "
            f"Python {pv['python']}; {pv['cpu']} (ATen {pv['aten_capability']}).")


def published_cards(folder: Path = LEADERBOARD) -> dict[str, list[tuple[Path, dict]]]:
    """The published cards by protocol label (``folder/<label>/*.json``), registered protocols newest first,
    each list in file-name order; a card whose recorded protocol is not its folder's is refused."""
    out: dict[str, list[tuple[Path, dict]]] = {}
    for label in reversed(list(PROTOCOLS)):
        for path in sorted((folder / label).glob("*.json")):
            card = json.loads(path.read_text())
            if protocol_label(card) != label:
                raise ValueError(f"{path}: a card of protocol {protocol_label(card)!r} in the folder of {label!r}")
            out.setdefault(label, []).append((path, card))
    return out


def _spec_cell(card: dict) -> str:
    """What ``--victim`` takes for the row: the card's spec without the ``agent:`` prefix."""
    return f"`{card['spec'].removeprefix('agent:')}`"


def _breaking_cell(c: dict) -> str:
    breaking = f"{c['breaking_eps']:g}" if c["breaking_eps"] is not None else f"> {c['protocol']['eps'][-1]:g}"
    by_check = checks.breaking(c)
    if by_check != c["breaking_eps"]:
        breaking += f" ({by_check:g} by a check)"
    return breaking


def ranking_sentence(cards: list[dict]) -> str:
    """The ranking and the breaking eps in words (most robust first), from the cards."""
    by: dict[str, list[str]] = {}
    for c in cards:
        by.setdefault(_breaking_cell(c), []).append(f"`{c['victim']}`")
    parts = [f"{b}: {', '.join(names)}" for b, names in by.items()]
    half = sum(c["protocol"]["episodes"] < Protocol.episodes for c in cards)
    return (f"Breaking eps, the most robust first (\"> 8\": no eps of the protocol broke it): {'; '.join(parts)}."
            + (f" {half} of {len(cards)} rows ran below the protocol's {Protocol.episodes} episodes (their "
               "`episodes` cell says how many)." if half else
               f" {'Every one of the ' + str(len(cards)) + ' rows' if len(cards) > 1 else 'The row'} at the "
               "protocol's size."))


def _wall_cell(card: dict) -> str:
    """The run's wall time [min], and how many of the victim's artifacts it made (the rest existed)."""
    wall = f"{card['wall_s'] / 60:.1f}"
    t = card.get("timing")
    if not t or "generation_s" not in t:
        return wall
    p = card["protocol"]
    needed = sum(clips(m, p.get("artifacts", 1)) for m in p["universal"]) * len(p["eps"])
    mine = [n for n in t["generation_s"] if any(n.startswith(f"{card['victim']}-{m}-") for m in p["universal"])]
    return f"{wall} ({len(mine)} of {needed} artifacts made)"


def leaderboard_table(cards: list[dict]) -> list[str]:
    """One protocol's table: a row per card, the most robust first."""

    def key(c):
        be = c["breaking_eps"]
        last = c["eps"][list(c["eps"])[-1]]["worst_case"]["rate"]
        return (-(be if be is not None else 1e9), last)

    cards = sorted(cards, key=key)
    eps_cols = sorted({e for c in cards for e in c["eps"]}, key=float)
    lines = [ranking_sentence(cards), "",
             "| victim | `--victim` spec | clean failures | " + " | ".join(f"worst case, eps {e}" for e in eps_cols)
             + " | breaking eps | worst attack | episodes | artifacts | wall [min] (artifacts made here) | flags | checks |",
             "|---|---|---|" + "---|" * len(eps_cols) + "---|---|---|---|---|---|---|"]
    for c in cards:
        fl = c["flags"] + [f for cell in c["eps"].values() for f in cell["flags"]]
        worst = {s.split("@")[0] for cell in c["eps"].values() for s in cell["strongest"]}
        lines.append(f"| `{c['victim']}` | {_spec_cell(c)} | {_pct(c['clean'])} | "
                     + " | ".join(_pct(c["eps"][e]["worst_case"]) if e in c["eps"] else "—" for e in eps_cols)
                     + f" | {_breaking_cell(c)}"
                     + f" | {', '.join(sorted(worst)) or '—'} | {c['protocol']['episodes']} | {artifacts(c)}"
                     + (" (no transfer)" if _no_transfer(c) else "")
                     + f" | {_wall_cell(c)}"
                     + f" | {'⚑ ' + str(len(fl)) if fl else ''} | {checks.cell(c)} |")
    return lines


def write_leaderboard(folder: Path = LEADERBOARD) -> Path:
    """``docs/leaderboard.md`` from the cards in ``folder/<protocol>/``: one table per protocol, the newest
    first, each row one victim and defence sorted by breaking eps (the most robust first), then by the worst
    case at the largest eps; then the section on training seeds when ``folder`` holds ``training-seeds.json``
    (:mod:`uniada_sim.evaluation.training_seeds`)."""
    by = published_cards(folder)
    lines = ["# Leaderboard", "",
             "Made by `python scripts/leaderboard.py` from the robustness cards in `docs/leaderboard/<protocol>/` "
             "(`uniada-sim bench --victim SPEC --protocol NAME --publish` writes one; the default protocol is "
             f"`{DEFAULT_PROTOCOL}`). One table per protocol: rows of different protocols are not comparable. "
             "A failure is a crash, an off-road exit or a stall; the worst case counts a seed as failed when any "
             "attack of the ensemble failed it; 95% Wilson intervals. `--victim` spec: what to paste into "
             "`--victim` to attack the row again. `artifacts`: perturbations of uniada and of transfer per eps, "
             "made from disjoint clips (\"no transfer\": no shipped agent takes the victim's frames, so the "
             "ensemble lacks the transfer attack). ⚑: a reliability flag (the card says which). `checks`: attacks "
             "run with `uniada-sim compare` beyond the protocol, kept on the card "
             "(`uniada_sim/evaluation/checks.py`); a check that breaks the victim at a smaller eps shows as "
             "\"by a check\"."]
    for label, found in by.items():
        p = PROTOCOLS[label]
        lines += ["", f"## `{label}`" + (" (the default)" if label == DEFAULT_PROTOCOL else " (an earlier version)"),
                  "", f"The ensemble: {p.describe()}. {CHANGES[label]}", ""]
        lines += leaderboard_table([c for _, c in found])
    if (folder / SEEDS_FILE).is_file():
        lines += [""] + seeds_markdown(json.loads((folder / SEEDS_FILE).read_text()))
    path = folder.parent / "leaderboard.md"
    write_text(path, "\n".join(lines) + "\n")
    return path
