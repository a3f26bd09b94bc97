"""The command line's vocabulary: argument types that refuse bad values in one line, the option groups
shared by several subcommands (:mod:`uniada_sim.cli_parsers` builds every subcommand's parser from them),
and the checks run on the parsed arguments before any work. No torch import: ``--help`` stays fast.

One name per idea across subcommands (:data:`VOCABULARY`); older spellings are rewritten with one
line each (:data:`DEPRECATED`); ``--agent`` and ``--model`` stay plain aliases of ``--victim``.
"""
from __future__ import annotations

import argparse
import inspect
import os
import re
from dataclasses import fields
from pathlib import Path

from uniada_sim import inputs
from uniada_sim.attacks import KINDS as ATTACK_KINDS
from uniada_sim.evaluation.seeds import EVAL_SEED
from uniada_sim.storage.datasets import KINDS as DATASET_KINDS
from uniada_sim.rerun_server import ServeError, check_ports


#: the checked values the API takes too (:mod:`uniada_sim.inputs`): one check, one refusal, both entry points
MAX_COUNT, MAX_SEED = inputs.MAX_COUNT, inputs.MAX_SEED
#: a whole number from 1 to MAX_COUNT (episodes, runs, clips, frames, workers)
count = inputs.parser(inputs.COUNT)
#: an episode / run seed (highway-env refuses negative seeds)
seed = inputs.parser(inputs.SEED)
#: an L-inf bound or noise amplitude in pixel levels out of 255 (refuses nan)
levels = inputs.parser(inputs.LEVELS)
#: a finite number >= 0
non_negative = inputs.parser(inputs.NON_NEGATIVE)
#: perturbations per universal attack and eps in sweep and bench
artifacts_per_cell = inputs.parser(inputs.ARTIFACTS)


def path_arg(text: str) -> Path:
    """argparse type: a file or folder path, not empty (``--out ''`` would name the current folder) and without
    a NUL byte (no system takes one)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected a path")
    if "\x00" in text:
        raise argparse.ArgumentTypeError(f"{text!r}: a path holds no NUL byte")
    return Path(text)


def boolean(text: str) -> bool:
    """argparse type: true/false (also 1/0, yes/no)."""
    t = text.strip().lower()
    if t not in ("1", "true", "yes", "0", "false", "no"):
        raise argparse.ArgumentTypeError(f"{text!r}: expected true or false")
    return t in ("1", "true", "yes")


def field_help(cls) -> dict[str, str]:
    """{field: its comment} from a dataclass's source. Comment lines indented deeper than the fields
    continue the comment above them; comment lines at the fields' indentation are block comments and
    belong to no flag."""
    out, last, indent = {}, None, None
    for line in inspect.getsource(cls).splitlines():
        m = re.match(r"(\s+)(\w+): [^#]*?(?:#\s*(.*))?$", line)
        if m and not line.strip().startswith("#"):
            last, indent = m.group(2), len(m.group(1))
            out[last] = (m.group(3) or "").strip()
        elif last and re.match(r"\s+#", line):
            if len(line) - len(line.lstrip()) > indent:
                out[last] += " " + line.strip().lstrip("#").strip()
            else:
                last = None
        elif line.strip().startswith("def "):
            break
    return out


def _default(f):
    return f.default if not callable(f.default_factory) else f.default_factory()


def add_dataclass_args(p, cls, float_lists=(), skip=(), prefix: str = "") -> None:
    """One flag per field of ``cls``: ``--field-name``, typed by its default, help = its comment (units in
    brackets there) and its default. A nested dataclass field gives ``--<field>-<inner field>`` flags;
    ``skip`` names fields (``"expert.noise_std"``) that get no flag."""
    from dataclasses import is_dataclass

    helps = field_help(cls)
    for f in fields(cls):
        default = _default(f)
        if prefix and f"{prefix[:-1]}.{f.name}" in skip:
            continue
        if is_dataclass(default):
            add_dataclass_args(p, type(default), float_lists, skip, prefix=f"{prefix}{f.name}_")
            continue
        flag = "--" + (prefix + f.name).replace("_", "-")
        text = f"{helps.get(f.name, '')} (default: {default})".strip()
        dest = prefix + f.name
        if isinstance(default, bool):
            p.add_argument(flag, dest=dest, type=boolean, default=default, help=text)
        elif isinstance(default, (list, tuple)):
            p.add_argument(flag, dest=dest, type=float if f.name in float_lists else str, nargs="+", default=default,
                           help=text)
        else:
            p.add_argument(flag, dest=dest, type=type(default), default=default, help=text)


def dataclass_from_args(cls, args, skip=(), prefix: str = ""):
    """The instance of ``cls`` the flags of :func:`add_dataclass_args` describe (skipped fields: defaults)."""
    from dataclasses import is_dataclass

    kw = {}
    for f in fields(cls):
        default = _default(f)
        if is_dataclass(default):
            kw[f.name] = dataclass_from_args(type(default), args, skip, prefix=f"{prefix}{f.name}_")
        elif hasattr(args, prefix + f.name):
            value = getattr(args, prefix + f.name)
            kw[f.name] = tuple(value) if isinstance(default, tuple) else value
    return cls(**kw)


class _Once(argparse.Action):
    """Store a value given under one of several names at most once (--victim / --agent / --model)."""

    def __call__(self, parser, namespace, value, option_string=None):
        seen = getattr(namespace, f"_{self.dest}_given", None)
        if seen is not None and value != seen[1]:
            parser.error(f"{seen[0]} {seen[1]} and {option_string} {value}: give the {self.dest} once")
        setattr(namespace, f"_{self.dest}_given", (option_string, value))
        setattr(namespace, self.dest, value)


def add_victim_arg(p, required: bool = True, default: str | None = None, aliases=("--agent",)) -> None:
    from uniada_sim.victims import help_text

    p.add_argument("--victim", *aliases, dest="victim", action=_Once, required=required and default is None,
                   default=default, metavar="SPEC", help=f"the model attacked or driven: {help_text()}"
                   + (f" (default: {default})" if default else "") + f"; {'/'.join(aliases)} is an alias")


def add_scenario_arg(p) -> None:
    p.add_argument("--scenario", default=None,
                   help="scenario name (envs/<name>.toml) or .toml path (default: the agent's own; required for "
                        "other victims)")


def add_direction_args(p) -> None:
    p.add_argument("--steer-direction", type=int, default=1, choices=[1, -1],
                   help="the attack goal for steering: +1 push right (default), -1 left")
    p.add_argument("--acc-direction", type=int, default=1, choices=[1, -1],
                   help="+1 push acceleration up (default), -1 down (CoIL three-objective mode: throttle follows "
                        "it, brake opposes it)")


def add_hyper_args(p) -> None:
    p.add_argument("--preset", default=None,
                   help="hyperparameter preset of each attack (default: authors, the UniAda authors' settings; "
                        "uniada/uniequal/single-*: paper-table; pa: reach-bound; deepbillboard: signed-best; "
                        "deepmaneuver: symmetric)")
    p.add_argument("--param", action="append", default=[], metavar="[METHOD.]KEY=VALUE",
                   help="override one hyperparameter (repeatable), checked against the attack's signature, "
                        "e.g. --param epochs=50 --param uniada.lr=2/255; see each attack's docstring")


def add_pool_args(p) -> None:
    p.add_argument("--backend", default="process", choices=["process", "ray", "serial"],
                   help="where episodes run (default: process, a local pool; ray honours RAY_ADDRESS)")
    p.add_argument("--workers", type=count, default=os.cpu_count() or 1, help="worker processes (default: the cores)")


def pool_of(args):
    """Where the parsed command runs its episodes (--backend, --workers)."""
    from uniada_sim.workers import Pool

    return Pool(args.backend, args.workers)


def add_metric_arg(p) -> None:
    from uniada_sim.evaluation.episode_metrics import KINDS as METRIC_KINDS  # a torch-free table

    p.add_argument("--metric", action="append", default=[], choices=sorted(METRIC_KINDS), metavar="NAME",
                   help="also measure a closed-loop metric per episode, with its mean and interval in the report "
                        "(repeatable): " + "; ".join(f"{k}: {v.description}" for k, v in sorted(METRIC_KINDS.items())))


def add_video_arg(p) -> None:
    p.add_argument("--video", type=path_arg, default=None, metavar="FILE.mp4",
                   help="write one seed's episodes, clean and attacked camera views side by side with the steering "
                        "arrows and the failure moment marked, as an MP4")
    p.add_argument("--video-seed", type=seed, default=None, help="the seed --video shows (default: the first seed)")


def add_rerun_args(p) -> None:
    """The shared option set of every command that can log to rerun."""
    g = p.add_argument_group("rerun")
    g.add_argument("--rerun", action="store_true", help="log to rerun (default: save to recordings/<command>.rrd)")
    g.add_argument("--save", type=path_arg, default=None, help="write the rerun log to this .rrd file")
    g.add_argument("--spawn", action="store_true", help="open the native rerun viewer")
    g.add_argument("--serve", action="store_true",
                   help="serve the web viewer (port 9090, data on 9876) on --bind, and keep serving after the run "
                        "until Ctrl-C or --serve-for seconds")
    g.add_argument("--bind", default="127.0.0.1",
                   help="address --serve listens on (default: 127.0.0.1, this machine only); another address "
                        "exposes the logged frames to the network and prints a warning")
    g.add_argument("--serve-for", type=float, default=None, metavar="SECONDS",  # checked in check_before_work
                   help="with --serve: stop serving this many seconds after the run (default: until Ctrl-C)")
    g.add_argument("--rerun-episodes", type=int, default=1, help="episodes to log (rollout commands; default: 1)")


def rerun_options(args):
    """The :class:`uniada_sim.viz.RerunOptions` the flags of :func:`add_rerun_args` give (viz is imported
    here, not at the top: --help stays light)."""
    from uniada_sim.viz import RerunOptions

    return RerunOptions(rerun=args.rerun, save=args.save, spawn=args.spawn, serve=args.serve, bind=args.bind,
                        serve_for=args.serve_for, episodes=args.rerun_episodes)


def check_serve_ports(args) -> None:
    """For :func:`check_before_work`: with --serve, the ports must be free on --bind before any long work
    (compare logs its episodes only at the end). One line naming the command, as check_before_work's own."""
    if not getattr(args, "serve", False):
        return
    try:
        check_ports(args.bind)
    except ServeError as err:
        raise SystemExit(f"uniada-sim {args.command}: {err}") from None


def add_attack_common(p, offline: bool = False) -> None:
    add_victim_arg(p, aliases=("--agent", "--model") if offline else ("--agent",))
    p.add_argument("--recording", type=path_arg, required=not offline,
                   help="recording (.h5) whose frames are attacked (the same as --dataset recording:PATH)")
    if offline:
        p.add_argument("--dataset", action="append", default=[],
                       help=f"PREFIX:PATH clip ({', '.join(f'{k}:' for k in DATASET_PREFIXES)}); repeatable")
    p.add_argument("--eps", type=levels, default=2.0, help="L-inf bound [pixel levels out of 255] (default: 2)")
    p.add_argument("--clips", type=count, default=1, help="number of clips: clip k = episode k (default: 1)")
    p.add_argument("--clip-len", type=count, default=60, help="frames per clip from the episode start (default: 60)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the attack's random start (default: 0)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default: cpu)")
    add_direction_args(p)
    add_hyper_args(p)


DEFAULT_VICTIM = "highway-pilotnet"
#: the registries' names, read from their torch-free tables (attacks.KINDS, storage.datasets.KINDS): --help
#: imports neither torch nor cv2
ATTACK_NAMES = tuple(ATTACK_KINDS)
DATASET_PREFIXES = tuple(DATASET_KINDS)
UNIVERSAL_ATTACK_NAMES = tuple(n for n, k in ATTACK_KINDS.items() if k.universal)
#: the --world-param keys, written out so --help imports no torch (tests check them against uniada-world's
#: signature and the rounds' defaults)
WORLD_ATTACK_KEYS = ("lr", "epochs", "bs", "jitter_lateral", "jitter_heading", "brightness", "contrast", "blur", "tv",
                     "beta", "gamma", "lr_grad", "decay", "decay_every", "objectives")
WORLD_ROUND_KEYS = ("rounds", "round_episodes", "round_epochs", "fail_weight", "round_frames", "offset_weight",
                    "near_miss")
#: universal attacks that drive the victim to generate (compare and sweep only, not attack / offline)
CLOSED_LOOP_ATTACK_NAMES = tuple(n for n, k in ATTACK_KINDS.items() if k.closed_loop)
FRAME_ATTACK_NAMES = tuple(n for n in ATTACK_NAMES if n not in CLOSED_LOOP_ATTACK_NAMES)
TRAIN_SKIP = ("expert.noise_std", "expert.noise_prob")  # DART sets the teacher's noise per episode


#: old spellings, per command -> the one name every command uses now (each use prints one line)
DEPRECATED = {
    "drive": {"--eps": "--noise-eps", "--noise": "--noise-eps", "--methods": "--conditions"},
    "compare": {"--out-dir": "--out", "--methods": "--conditions"},
    "offline": {"--out-dir": "--out"},
    "sweep": {"--out-dir": "--out", "--victims": "--victim", "--methods": "--conditions"},
}

VOCABULARY = """\
The same flag means the same thing on every command:
  --victim SPEC     the model driven or attacked (--agent is an alias)
  --conditions      the ways of driving compared on drive / compare / sweep (clean, noise, attacks);
                    --method / --methods name the attacks of attack / offline, which drive nothing
  --eps LEVELS      the attack's L-inf bound in pixel levels out of 255 (drive's noise: --noise-eps)
  --out PATH        where the command writes (a file for record / attack, a folder otherwise)
  --episodes N      drive: 50 (the cards' size); compare: 20 (the main job); sweep: 10 per cell
  --seed N          the first episode seed on the closed-loop commands (default 100000, never a training
                    or generation seed); the attack's random seed on attack / offline (default 0)
  --workers N       episode processes (default: the cores; each runs torch on 1 thread, so workers x
                    threads never exceed the cores); compare, sweep and bench also make the artifacts they
                    lack side by side, one per worker (the local pool only); UNIADA_SIM_THREADS=N sets the threads of the work
                    done in the main process (generation, offline attacks; default 1: measured no faster
                    with 2 on an idle host and 4.5x slower on a loaded one; train: the cores)
Old spellings (--out-dir, --victims, --methods on drive / compare / sweep, drive --eps) still work and
print one line naming the new one."""


def canonical_argv(argv: list[str]) -> tuple[list[str], list[str]]:
    """``argv`` with the deprecated spellings of :data:`DEPRECATED` replaced, and one note per replacement."""
    command = next((a for a in argv if not a.startswith("-")), None)
    table = DEPRECATED.get(command, {})
    out, notes = [], []
    for a in argv:
        flag, eq, value = a.partition("=")
        if flag in table:
            notes.append(f"uniada-sim {command}: {flag} is deprecated; use {table[flag]}")
            a = table[flag] + eq + value
        out.append(a)
    return out, list(dict.fromkeys(notes))


def _check_writable(cmd: str, flag: str, path: Path, is_folder: bool = False) -> None:
    """A file can be written at ``path`` (its folder exists or can be made, and is writable), checked before
    the work whose result it would hold: a path under a regular file or on a read-only filesystem is
    one line now, not an error after the run."""
    folder = path if is_folder else path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if folder.exists() and not folder.is_dir():
        raise SystemExit(f"{cmd}: {flag} {path}: {folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise SystemExit(f"{cmd}: {flag} {path}: {folder} is not writable")


def _check_distinct(cmd: str, args) -> None:
    """No output is an input or another output: ``attack --out`` onto its own --recording would replace
    the data it reads, and ``drive --record X --json X`` would write one file twice."""
    outs = [(f"--{f}", Path(getattr(args, f))) for f in ("out", "json", "record", "save", "plot", "video")
            if isinstance(getattr(args, f, None), Path)]
    ins = [(f"--{f.replace('_', '-')}", Path(p)) for f in ("recording", "texture", "scenario")
           for p in [getattr(args, f, None)] if isinstance(p, (str, Path)) and p and Path(p).is_file()]
    ins += [("--perturbation", Path(p)) for p in getattr(args, "perturbation", None) or []]
    seen: list[tuple[str, Path]] = []
    for flag, path in outs:
        for other, q in ins + seen:
            same = path.resolve() == q.resolve() or (path.exists() and q.exists() and os.path.samefile(path, q))
            if same:
                raise SystemExit(f"{cmd}: {flag} {path} is also {other}: an output never replaces an input or "
                                 "another output; choose another file")
        seen.append((flag, path))


def check_before_work(args) -> None:
    """Options that are only used at the end of a run (rerun, output files, device) checked at its start."""
    import ipaddress

    cmd = f"uniada-sim {args.command}"
    if hasattr(args, "serve"):
        if args.rerun_episodes < 1:
            raise SystemExit(f"{cmd}: --rerun-episodes {args.rerun_episodes}: expected a whole number >= 1")
        if args.serve_for is not None and not 0 <= args.serve_for < float("inf"):
            raise SystemExit(f"{cmd}: --serve-for {args.serve_for}: expected seconds >= 0")
        if not args.serve and (args.serve_for is not None or args.bind != "127.0.0.1"):
            raise SystemExit(f"{cmd}: --serve-for / --bind only apply with --serve")
        try:
            ipaddress.ip_address(args.bind)
        except ValueError:
            raise SystemExit(f"{cmd}: --bind {args.bind!r}: expected an IP address such as 127.0.0.1") from None
        if ":" in args.bind:
            raise SystemExit(f"{cmd}: --bind {args.bind}: rerun's server takes an IPv4 address here (127.0.0.1 for "
                             "this machine only, 0.0.0.0 for every interface)")
        check_serve_ports(args)  # busy ports: one line now, not after the episodes
    video = getattr(args, "video", None)
    if video is not None and video.suffix.lower() != ".mp4":
        raise SystemExit(f"{cmd}: --video {video}: expected a file name ending in .mp4")
    for flag in ("out", "json", "record", "save", "plot", "video"):
        path = getattr(args, flag, None)
        if isinstance(path, Path) and path.is_dir():
            raise SystemExit(f"{cmd}: --{flag} {path}: is a folder; expected a file path")
        if isinstance(path, Path):
            _check_writable(cmd, f"--{flag}", path)
    if isinstance(getattr(args, "out_dir", None), Path):
        _check_writable(cmd, "--out", args.out_dir, is_folder=True)
    _check_distinct(cmd, args)
    vs, first, n = getattr(args, "video_seed", None), getattr(args, "seed", None), getattr(args, "episodes", None)
    first = EVAL_SEED if first is None and args.command == "drive" else first
    if vs is not None and isinstance(first, int) and isinstance(n, int) and not first <= vs < first + n:
        raise SystemExit(f"{cmd}: --video-seed {vs}: not one of the episodes this run counts (seeds {first}.."
                         f"{first + n - 1}); the video shows an episode of the report")
    if args.command == "attack" and args.out.exists() and not args.overwrite:
        raise SystemExit(f"{cmd}: --out {args.out}: exists; --overwrite replaces it (or choose another file)")
    if getattr(args, "device", None) not in (None, "cpu"):
        import torch

        try:
            dev = torch.device(args.device)
        except RuntimeError:
            raise SystemExit(f"{cmd}: --device {args.device!r}: expected cpu or cuda[:N]") from None
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise SystemExit(f"{cmd}: --device {args.device}: this torch build or machine has no CUDA device")
        if dev.type not in ("cpu", "cuda"):
            raise SystemExit(f"{cmd}: --device {args.device!r}: expected cpu or cuda[:N]")
