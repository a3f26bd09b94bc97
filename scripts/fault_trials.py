"""Kill record, offline, compare, sweep, train and bench --publish at random points, resume, and check the
result equals an uninterrupted run.

    python scripts/fault_trials.py --trials 3 [--seed 0] [--out runs/fault-trials] [--json results/fault-trials.json]

Per command: one uninterrupted reference run, then ``--trials`` runs each killed (SIGKILL or SIGINT, drawn)
at a time drawn uniformly from 10-90% (``--window``) of the reference's wall time, then resumed by the same command (train
with ``resume=True``). Equal means: the recording's frames, the offline rows' ME, the closed-loop rows'
outcomes and distances, the trained weights, bit for bit; and no stale lock left (an output's ``.lock`` or a
generated file's ``<file>.lock``). ``bench`` runs a 2-episode, 1-artifact bench with ``--publish`` in a copy of
the package (so that it publishes into the copy's ``docs/leaderboard/``, emptied of the victim's card), each
trial in its own folder with its own cache of generated perturbations, so that a kill can land while an
artifact is made; equal there also means the published card's cells, clean row and breaking eps, and the
card in ``bench.json`` being the one published. Prints one line per trial and a table; writes ``trials.json``
(and ``--json``, a result file with provenance). Everything runs on a 2 s highway scenario.
"""
from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
AGENT = ROOT / "agents" / "highway-pilotnet"
TRAIN = ("import sys; from uniada_sim.policies.train import train; "
         "from uniada_sim.policies.train_config import TrainConfig; "
         "train(TrainConfig(scenario=sys.argv[1], arch='pilotnet', out=sys.argv[2], seed=3, clean_episodes=2, "
         "noisy_episodes=1, epochs=3, dagger_iters=1, dagger_episodes=1, dagger_epochs=1, dagger_noise_from=1, "
         "final_epochs=1, batch_size=8, workers=1), resume=True, log=lambda *a: None)")


def commands(scenario: Path, rec: Path) -> dict:
    """name -> (argv builder for an output path, reader of what must be equal, extra resume flags[, setup of
    the output path returning the run's cwd and environment])."""
    cli = [str(Path(sys.executable).with_name("uniada-sim"))]  # the console script, as a user runs it
    return {
        "record": (lambda out: cli + ["record", "--scenario", str(scenario), "--episodes", "12", "--out", str(out)],
                   lambda out: _recording(out), lambda out: ["--resume"]),
        "offline": (lambda out: cli + ["offline", "--agent", str(AGENT), "--recording", str(rec), "--clips", "6",
                                       "--clip-len", "8", "--methods", "fgsm,pa", "--runs", "2", "--out", str(out)],
                    lambda out: _rows(out / "rows.jsonl", ("method", "clip", "run"), ("ME_steer_deg", "ME_acc_ms2")),
                    lambda out: []),
        "compare": (lambda out: cli + ["compare", "--agent", str(AGENT), "--scenario", str(scenario), "--conditions",
                                       "noise", "--episodes", "6", "--workers", "1", "--out", str(out)],
                    lambda out: _rows(out / "episodes.jsonl", ("condition", "seed"), ("failure", "distance_m")),
                    lambda out: []),
        "sweep": (lambda out: cli + ["sweep", "--victim", "highway-pilotnet", "--scenario", str(scenario),
                                     "--conditions", "noise", "--eps", "2,8", "--episodes", "3", "--workers", "1",
                                     "--out", str(out)],
                  lambda out: _rows(out / "highway-pilotnet" / "episodes.jsonl", ("condition", "seed"),
                                    ("failure", "distance_m")),
                  lambda out: []),
        "train": (lambda out: [sys.executable, "-c", TRAIN, str(scenario), str(out)],
                  lambda out: _weights(out / "model.safetensors"), lambda out: []),
        "bench": (lambda out: cli + ["bench", "--victim", "highway-pilotnet", "--scenario", str(scenario),
                                     "--episodes", "2", "--artifacts", "1", "--workers", "1", "--out", str(out / "b"),
                                     "--publish"],
                  lambda out: _bench(out), lambda out: [], _bench_tree),
    }


#: what a bench card's outcome is: everything but where and how long (timing, wall time, provenance)
CARD_OUTCOME = ("victim", "spec", "weights_sha256", "scenario", "protocol", "clean", "eps", "breaking_eps", "flags")


def _bench_tree(out: Path) -> tuple[Path, dict]:
    """A copy of the package beside the run, its leaderboard without the victim's card, so that --publish
    writes there and not into this checkout; agents read from this checkout."""
    import os

    tree = out / "tree"
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(ROOT / "uniada_sim", tree / "uniada_sim", ignore=ignore)
    shutil.copytree(ROOT / "envs", tree / "envs", ignore=ignore)
    shutil.copytree(ROOT / "docs" / "leaderboard", tree / "docs" / "leaderboard")
    shutil.copy2(ROOT / "docs" / "leaderboard.md", tree / "docs" / "leaderboard.md")
    for card in (tree / "docs" / "leaderboard").glob("*/highway-pilotnet.json"):
        card.unlink()
    env = {**os.environ, "PYTHONPATH": str(tree), "UNIADA_SIM_AGENTS": str(ROOT / "agents")}
    return out, env


def _bench(out: Path):
    card = json.loads((out / "b" / "bench.json").read_text())
    published = json.loads((out / "tree" / "docs" / "leaderboard" / "standard-v2" / "highway-pilotnet.json").read_text())
    board = (out / "tree" / "docs" / "leaderboard.md").read_text()
    v2 = board.split("## `standard-v2`", 1)[-1].split("\n## ", 1)[0]  # the default protocol's table
    outcome = {k: published.get(k) for k in CARD_OUTCOME}
    return (_rows(out / "b" / "episodes.jsonl", ("condition", "seed"), ("failure", "distance_m")), outcome,
            {k: card.get(k) for k in CARD_OUTCOME} == outcome, "highway-pilotnet" in v2)


def _recording(path: Path):
    import numpy as np

    from uniada_sim.storage.recording import Recording

    with Recording(path) as rec:
        return [np.asarray(ep.frames[()]).tobytes() for ep in rec], rec.complete


def _rows(path: Path, key, values):
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    return sorted((tuple(r[k] for k in key), tuple(r[v] for v in values)) for r in rows)


def _weights(path: Path):
    from safetensors.torch import load_file

    return {k: v.numpy().tobytes() for k, v in sorted(load_file(str(path)).items())}


def _locks(out: Path) -> list[str]:
    """Lock files left behind: the output's own and those of files it generated."""
    if out.is_file() or out.suffix == ".h5":
        return [str(p) for p in out.parent.glob(out.name + ".lock")]
    return sorted({str(p) for p in [*out.rglob(".lock"), *out.rglob("*.lock")]}) if out.exists() else []


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", default=None, help="comma list of commands (default: all five)")
    p.add_argument("--window", default="0.1,0.9",
                   help="kill times as fractions of the reference's wall time, LOW,HIGH (default: 0.1,0.9)")
    p.add_argument("--out", type=Path, default=Path("runs/fault-trials"))
    p.add_argument("--json", type=Path, default=None, help="also write the trials as a result file with provenance")
    args = p.parse_args(argv)
    rng = random.Random(args.seed)
    work = args.out.resolve()
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    text = (ROOT / "envs" / "highway.toml").read_text()
    scenario = work / "short.toml"
    scenario.write_text(text.replace("duration = 40 ", "duration = 2 ").replace("vehicles_count = 20", "vehicles_count = 5"))
    rec = work / "clips.h5"
    subprocess.run([str(Path(sys.executable).with_name("uniada-sim")), "record", "--scenario", str(scenario), "--episodes", "12",
                    "--out", str(rec)], check=True, capture_output=True, cwd=work)
    results = []
    for name, (argv_of, read, resume_extra, *setup) in commands(scenario, rec).items():
        if args.only and name not in args.only.split(","):
            continue
        prepare = setup[0] if setup else (lambda out: (work, None))
        ref_out = work / f"{name}-ref" if name != "record" else work / "record-ref.h5"
        cwd, env = prepare(ref_out)
        t0 = time.time()
        subprocess.run(argv_of(ref_out), check=True, capture_output=True, cwd=cwd, env=env)
        wall = time.time() - t0
        want = read(ref_out)
        for t in range(args.trials):
            out = work / f"{name}-{t}" if name != "record" else work / f"record-{t}.h5"
            cwd, env = prepare(out)
            sig = rng.choice([signal.SIGKILL, signal.SIGINT])
            when = rng.uniform(*map(float, args.window.split(","))) * wall
            proc = subprocess.Popen(argv_of(out), cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                    text=True)
            time.sleep(when)
            finished_first = proc.poll() is not None
            proc.send_signal(sig)
            _, err = proc.communicate(timeout=120)
            traceback = "Traceback" in err or "what():" in err
            resumed = subprocess.run(argv_of(out) + resume_extra(out), capture_output=True, text=True, cwd=cwd, env=env)
            equal = resumed.returncode == 0 and read(out) == want
            row = {"command": name, "trial": t, "signal": sig.name, "kill_at_s": round(when, 2),
                   "reference_s": round(wall, 1), "finished_before_kill": finished_first, "traceback_on_kill": traceback,
                   "resume_rc": resumed.returncode, "equal": equal, "stale_locks": _locks(out),
                   **({"stderr_tail": err.strip().splitlines()[-3:]} if traceback else {})}
            results.append(row)
            print(json.dumps(row), flush=True)
    (work / "trials.json").write_text(json.dumps(results, indent=1) + "\n")
    from uniada_sim import tables  # here: the module itself imports no package code at its top

    table = tables.markdown(["command", "trials", "resumed equal", "no traceback on kill", "no stale lock"], [
        [f"`{name}`", len(rs), sum(r['equal'] for r in rs), sum(not r['traceback_on_kill'] for r in rs),
         sum(not r['stale_locks'] for r in rs)]
        for name in dict.fromkeys(r["command"] for r in results) for rs in [[r for r in results if r["command"] == name]]],
        align="lrrrr")
    print("\n" + "\n".join(table))
    print(f"wrote {work / 'trials.json'}")
    if args.json:
        sys.path.insert(0, str(ROOT))
        from uniada_sim.provenance import write_result

        print(f"wrote {write_result(args.json, {'table': table, 'trials': results}, command=' '.join(['python', *sys.argv]))}")
    return 0 if all(r["equal"] and not r["traceback_on_kill"] and not r["stale_locks"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
