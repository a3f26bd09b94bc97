"""Universal perturbations for the closed loop: the shipped artifact when it fits, else one generated now.

``compare`` (and later sweeps) name a universal method and an eps; :func:`ensure_perturbation` returns
``perturbations/<victim>-<method>[-<preset>][-<params digest>]-eps<eps>.npz`` when that shipped file
was made with the requested settings, else generates it into ``runs/perturbations/`` from 60 frames
of the victim's own clean driving (seed 50000, never an evaluation seed: :mod:`uniada_sim.evaluation.seeds`)
and saves it there.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

from uniada_sim.atomic import LockError, OutputLock
from uniada_sim.errors import Interrupted, warn
from uniada_sim.evaluation.seeds import GENERATION_FRAMES, GENERATION_SEED, generation_seed, round_seeds
from uniada_sim.sim.units import scenario_units
from uniada_sim.attacks import ATTACKS, resolve_params
from uniada_sim.attacks.settings import AttackSettings
from uniada_sim.attacks.uniada_cl import ROUND_KEYS
from uniada_sim.generation import uniada_cl
from uniada_sim.evaluation.conditions import directions_or_default
from uniada_sim.evaluation.offline import artifact_metadata, describe_result, measure, noop_flags, run_attack
from uniada_sim.storage.clip import Clip
from uniada_sim.evaluation.replay import drive_one
from uniada_sim.evaluation.report import count
from uniada_sim.sim.config import load_scenario
from uniada_sim.sim.env import CameraDrivingEnv
from uniada_sim.storage.artifact import load_perturbation, save_perturbation, victim_record
from uniada_sim.victims import load_victim
from uniada_sim.workers import Pool, pool as worker_pool, stop

SHIPPED_PERTURBATIONS = Path(__file__).resolve().parents[2] / "perturbations"
GENERATED_PERTURBATIONS = Path("runs/perturbations")
ATTACK_SEED = 0   # the attack's random start in every generated artifact (the clip's seed varies, this does not)


def artifact_name(victim_name: str, method: str, eps: float, preset: str | None, params: dict | None,
                  directions: dict | None = None) -> str:
    tag = "" if preset in (None, "authors") else f"-{preset}"
    if params:
        tag += "-" + hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:8]
    words = {"steer": "steer-left", "acc": "acc-down"}  # the default goal (right, up) keeps the plain name
    tag += "".join(f"-{words.get(o, o + '-neg')}" for o, d in sorted((directions or {}).items()) if d < 0)
    return f"{victim_name}-{method}{tag}-eps{eps:g}.npz"


def ensure_perturbation(gen: "Generation", log=print, progress: bool = True) -> Path:
    """The artifact ``gen`` names (``method`` at ``eps`` for a :class:`~uniada_sim.victims.Victim` driving
    ``scenario``, optimised for ``directions``, default: steer right, accelerate): found with matching
    settings, or generated now. ``clip`` k >= 1 makes it from another clip of the victim's driving
    (:func:`~uniada_sim.evaluation.seeds.generation_seed`; named ``...-clip<k>.npz``); uniada-cl has one.
    ``progress``: an epoch bar on stderr while it generates."""

    found = gen.find(log)
    if found is not None:
        return found
    target = GENERATED_PERTURBATIONS / gen.file_name()
    target.parent.mkdir(parents=True, exist_ok=True)
    with _maker_lock(target, log):  # one maker per file: a second run waits, then uses the first one's
        found = gen.find()
        if found is not None:
            log(f"using {found}, made by another run meanwhile")
            return found
        return _generate(gen, log, progress)


class _maker_lock:
    """The lock of one generated file (``<file>.lock``, :class:`~uniada_sim.atomic.OutputLock`): taken by the
    run that makes it; another run needing the same file waits for it (saying so once) instead of making a
    second copy that would replace the first under rows already made with it."""

    def __init__(self, path: Path, log=print, poll_s: float = 1.0):
        self.lock, self.log, self.poll_s = OutputLock.for_file(path), log, poll_s

    def __enter__(self):
        said = False
        while True:
            try:
                self.lock.__enter__()
                return self
            except LockError as err:
                if "in use by another run" not in str(err):
                    raise
                if not said:
                    self.log(f"waiting: {err}")
                    said = True
                time.sleep(self.poll_s)

    def __exit__(self, *exc):
        self.lock.__exit__(*exc)


def _generate(gen: "Generation", log, progress: bool) -> Path:
    victim, scenario, method, eps, preset, params = gen.victim, gen.scenario, gen.method, gen.eps, gen.preset, gen.params
    seed = ATTACK_SEED
    cls = ATTACKS[method]
    wanted = {**cls.hyperparameters(), **resolve_params(cls, preset, params)}
    wanted_dirs = directions_or_default(gen.directions)
    path = GENERATED_PERTURBATIONS / gen.file_name()
    units = scenario_units(scenario)
    if cls.closed_loop:  # uniada-cl: round 0 is the uniada artifact of the same UniAda settings
        start_path = ensure_perturbation(gen.start(), log, progress)
        start = load_perturbation(start_path, traces=True)
        clip = generation_clip(victim, scenario)
        log(f"generating {path}: {method}, closed-loop rounds from {start_path}")
        result, attack, seeds, rounds = uniada_cl.generate(victim, scenario, eps, seed, {**wanted}, start, clip, log)
        metrics = measure(attack, clip, result.tau, None, units)
        extra = {"generation_seeds": seeds, "rounds": rounds,
                 "recording": f"generated: closed-loop rounds on seeds {seeds[0]}-{seeds[-1]}"}
    else:
        drove = generation_seed(gen.clip)
        clip = generation_clip(victim, scenario, drove)
        log(f"generating {path}: {method} from the victim's own driving (seed {drove}, {len(clip.frames)} frames)")
        settings = AttackSettings(eps, {method: preset}, {method: params}, wanted_dirs, seed)
        result, metrics = run_attack(victim.model, clip, method, settings, units, progress=progress)  # a bar on stderr: compare does not sit silent while it generates
        extra = {"recording": f"generated: victim episode seed {drove}"}
    log(f"  {describe_result(result)}")
    for flag in noop_flags(result, metrics):
        warn(f"{path}: {flag}")
    save_perturbation(path, result.tau, artifact_metadata(
        result, metrics, clip, eps, seed, units, victim_record(victim),
        preset, wanted_dirs, recording_sha256=None, scenario=scenario, scenario_sha256=scenario_digest(scenario),
        **extra), result.traces)
    return path


def scenario_digest(scenario: str) -> str:
    """SHA-256 (16 hex) of a scenario's values: what an artifact generated from driving it depends on."""
    return hashlib.sha256(json.dumps(load_scenario(scenario).values, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _scenario_tag(victim, scenario: str) -> str:
    """Empty on the victim's own scenario file (so shipped names stay); else ``-on-<name>-<digest>``: an
    artifact made from driving another road, or the same name with other values, is another file."""
    own = getattr(victim, "scenario", None)
    if own is not None and scenario_digest(scenario) == scenario_digest(own):
        return ""
    return f"-on-{Path(scenario).stem}-{scenario_digest(scenario)[:8]}"


def _file_name(victim, method: str, eps: float, preset, params, directions: dict, clip: int,
               scenario: str | None = None) -> str:
    name = artifact_name(victim.name, method, eps, preset, params, directions).removesuffix(f"-eps{eps:g}.npz")
    name += _scenario_tag(victim, scenario) if scenario is not None else ""
    return name + f"-eps{eps:g}" + (f"-clip{clip}" if clip else "") + ".npz"


def find_perturbation(victim, method: str, eps: float, log=print, preset: str | None = None,
                      params: dict | None = None, directions: dict | None = None, clip: int = 0,
                      scenario: str | None = None) -> Path | None:
    """The shipped or generated artifact :func:`ensure_perturbation` would return without generating, or
    None; one made with other settings, weights or (``scenario`` given) on another road is named in ``log``
    and not used."""

    cls = ATTACKS[method]
    wanted = {**cls.hyperparameters(), **resolve_params(cls, preset, params)}
    wanted_dirs = directions_or_default(directions)
    if clip and cls.closed_loop:
        raise ValueError(f"{method}: one artifact per victim (its rounds drive fixed generation seeds); "
                         "--artifacts applies to the other universal attacks")
    name = _file_name(victim, method, eps, preset, params, wanted_dirs, clip, scenario)
    for path in (SHIPPED_PERTURBATIONS / name, GENERATED_PERTURBATIONS / name):
        if path.is_file():
            pert = load_perturbation(path)
            got = pert.metadata.get("hyperparameters", {})
            diff = {k: (got.get(k), v) for k, v in wanted.items()
                    if k != "objectives" and json.dumps(got.get(k), default=str) != json.dumps(v, default=str)}
            made = pert.metadata.get("directions") or {}
            if any(int(d) != int(wanted_dirs.get(o, d)) for o, d in made.items()):
                diff["directions"] = (made, wanted_dirs)
            if pert.metadata.get("victim_fingerprint") != victim.fingerprint:
                diff["victim weights"] = (str(pert.metadata.get("victim_fingerprint"))[:12], victim.fingerprint[:12])
            if scenario is not None:  # made from driving another road (or the same name with other values)
                made_on = pert.metadata.get("scenario_sha256")
                if made_on is not None and made_on != scenario_digest(scenario):
                    diff["scenario values"] = (made_on[:8], scenario_digest(scenario)[:8])
                elif made_on is None and Path(str(pert.metadata.get("scenario"))).stem != Path(scenario).stem:
                    diff["scenario"] = (pert.metadata.get("scenario"), Path(scenario).stem)
            if not diff:
                return path
            log(f"{path} was made with other settings ({', '.join(f'{k}: {a} != {b}' for k, (a, b) in diff.items())}); "
                "not used")
    return None


@dataclass(frozen=True)
class Generation:
    """One universal artifact a command needs: what :func:`ensure_perturbation` finds or makes."""
    victim: object                   #: a :class:`~uniada_sim.victims.Victim`; a worker reloads it from its spec
    scenario: str
    method: str
    eps: float                       #: L-inf bound [pixel levels out of 255]
    preset: str | None = None
    params: dict | None = None
    directions: dict | None = None
    clip: int = 0

    def ensure(self, log=print, progress: bool = True) -> Path:
        return ensure_perturbation(self, log, progress)

    def find(self, log=None) -> Path | None:
        """The file :meth:`ensure` would return without generating, or None (one made with other settings is
        named in ``log``; quietly without one)."""
        return find_perturbation(self.victim, self.method, self.eps, log or (lambda *a: None), self.preset,
                                 self.params, self.directions, self.clip, self.scenario)

    def file_name(self) -> str:
        """The name of the file it makes under ``runs/perturbations/`` (an omitted goal is the default one)."""
        return _file_name(self.victim, self.method, self.eps, self.preset, self.params,
                          directions_or_default(self.directions), self.clip, self.scenario)

    def start(self) -> "Generation | None":
        """The open-loop artifact a closed-loop generation starts from (uniada-cl's round 0), else None."""
        if not ATTACKS[self.method].closed_loop:
            return None
        base = {k: v for k, v in (self.params or {}).items() if k not in ROUND_KEYS} or None
        return replace(self, method="uniada", params=base, directions=None, clip=0)

    def ensure_timed(self, generation_s: dict | None = None, log=print) -> Path:
        """:meth:`ensure`, and the seconds it took in ``generation_s[file name]`` when it made the file."""
        t = time.perf_counter()
        had = self.find()
        path = had or self.ensure(log)
        if had is None and generation_s is not None:
            generation_s[path.name] = round(time.perf_counter() - t, 1)
        return path

    def key(self) -> str:
        """What names the file it makes (an omitted goal is the default one), and whose weights it is for."""
        return json.dumps([self.file_name(), self.victim.spec, self.victim.fingerprint, self.scenario])


def make_all(generations: list[Generation], pool: Pool = Pool(), log=print) -> int:
    """Make the artifacts of ``generations`` that no file holds yet side by side, one per worker of a local
    process pool (``pool.workers`` > 1; one torch thread each, as a generation in the main process runs unless
    ``UNIADA_SIM_THREADS`` says otherwise, in the victim's own precision, so the files are the same as made one
    after another). The open-loop ones first, then the closed-loop ones, whose round 0 is an open-loop
    artifact. A generation is one process's work on one core, so a bench's 21 made in order left the second
    core idle. Each artifact's lines are logged here as it is done. Returns how many were made here; the
    callers' own :func:`ensure_perturbation` then finds them (and makes in order, with its bar, whatever a
    serial or Ray pool, one worker, a victim off the CPU or a failure here left)."""

    if pool.backend != "process" or pool.workers < 2 or not all(on_cpu(g.victim) for g in generations):
        return 0
    todo: dict[str, Generation] = {}
    for g in generations:
        if g.find():
            continue
        start = g.start()  # a closed-loop generation's round 0 goes into the first wave
        if start is not None and not start.find():
            todo.setdefault(start.key(), start)
        todo.setdefault(g.key(), g)
    waves = [[g for g in todo.values() if not ATTACKS[g.method].closed_loop],
             [g for g in todo.values() if ATTACKS[g.method].closed_loop]]
    made = 0
    for wave in waves:
        if len(wave) < 2:  # one generation gains nothing from a pool: the caller makes it with its bar
            continue
        log(f"generating {len(wave)} artifacts, {min(pool.workers, len(wave))} at a time")
        jobs = [job_of(g) for g in wave]
        executor, done = worker_pool(min(pool.workers, len(wave))), 0
        try:
            for lines in executor.map(_make, jobs):
                done += 1
                for line in lines:
                    log(line)
        except KeyboardInterrupt:  # workers ignore SIGINT: stop them now rather than wait out their generations
            stop(executor)
            raise Interrupted(f"interrupted while generating: {count(made + done, 'artifact')} made side by side kept in "
                              f"{GENERATED_PERTURBATIONS}; run the command again to make the rest") from None
        except Exception as err:  # noqa: BLE001 - the caller's own pass makes what is left and raises its error
            executor.shutdown(wait=True)
            log(f"generating side by side stopped ({type(err).__name__}: {err}); the rest is made one by one")
            return made + done
        executor.shutdown(wait=True)
        made += done
    return made


def on_cpu(victim) -> bool:
    """Whether a worker reloading ``victim`` from its spec gets it where it is (workers load on the CPU)."""
    params = getattr(victim.model, "parameters", None)
    return all(t.device.type == "cpu" for t in params()) if callable(params) else True


def job_of(g: Generation) -> tuple:
    """What a worker needs to make ``g`` (picklable: the victim travels as its spec and precision)."""
    return (g.victim.spec, g.victim.precision, g.scenario, g.method, g.eps, g.preset, g.params, g.directions, g.clip)


def timed_make(job: tuple) -> tuple[list[str], float]:
    """Worker: :func:`_make` and the seconds it took."""
    t = time.perf_counter()
    lines = _make(job)
    return lines, time.perf_counter() - t


def _make(job: tuple) -> list[str]:
    """Worker: one generation on one torch thread; returns its lines for the parent to log."""
    import torch

    torch.set_num_threads(1)
    spec, precision, *args = job
    lines: list[str] = []
    Generation(load_victim(spec, precision=precision), *args).ensure(log=lines.append, progress=False)
    return lines


def reserved_seeds(method: str, preset: str | None = None, params: dict | None = None, artifacts: int = 1) -> list[int]:
    """The simulator seeds generating ``method``'s artifact here drives (before generating anything: a
    closed loop evaluated on them is refused at once, not after the generation)."""

    cls = ATTACKS.get(method)
    if cls is None or not cls.universal:
        return []
    if not cls.closed_loop:
        return [generation_seed(k) for k in range(artifacts)]
    hp = {**cls.hyperparameters(), **resolve_params(cls, preset, params)}
    return [GENERATION_SEED] + [s for k in range(1, hp["rounds"] + 1) for s in round_seeds(k, hp["round_episodes"])]


_CLIPS: dict[tuple, object] = {}  # this process's generation clips: the bench and compare ask for one many times


def generation_clip(victim, scenario: str, seed: int = GENERATION_SEED):
    """The first 60 frames of the victim's own clean driving on ``seed`` (default the generation seed: the
    frames universal attacks are made from). Driven once per process for a victim's weights, arithmetic,
    scenario values and seed (the episode is deterministic), then reused."""

    key = (victim.fingerprint, victim.precision, victim.spec, scenario,
           json.dumps(load_scenario(scenario).values, sort_keys=True, default=str), seed)
    if key not in _CLIPS:
        _CLIPS[key] = _drive_clip(victim, scenario, seed)
    return _CLIPS[key]


def _drive_clip(victim, scenario: str, seed: int):
    ep, _ = drive_one(CameraDrivingEnv(scenario), victim, "clean", seed, max_steps=GENERATION_FRAMES)
    return Clip(f"victim-seed{seed}[0:{len(ep.frames)}]", ep.frames, ep.speeds, "generated", seeds=(seed,))
