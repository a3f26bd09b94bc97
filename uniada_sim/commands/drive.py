"""``uniada-sim drive``: the victim (or the expert) drives clean or noisy episodes; the summary, a model
card, a recording of the same episodes."""
from __future__ import annotations

from pathlib import Path
import contextlib
import json

from uniada_sim.atomic import write_json
from uniada_sim.errors import UsageError
from uniada_sim.evaluation.closed_loop import Trial, evaluate
from uniada_sim.evaluation.summary import format_table, summarise
from uniada_sim.evaluation.conditions import Condition
from uniada_sim.evaluation.report import metrics_table
from uniada_sim.evaluation.seeds import EVAL_SEED
from uniada_sim.policies.card import write_card
from uniada_sim.sim.config import load_scenario
from uniada_sim.storage.recording import RecordingWriter
from uniada_sim.workers import Pool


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
        rows, _ = evaluate(Trial(victim, scenario, [modes[c] for c in conditions], episodes, seed, metrics=metrics), pool=pool, keep="clean" if record else None, desc="drive", on_kept=write)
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
