"""The third hardening pass's cases by class, before and after: each case's test run against this checkout's
package and against an earlier tree's, in one run.

    python scripts/probe_table.py --before /tmp/before45 [--tests-from 5c6ef62] [--json results/probe-table.json]

``--before`` is a worktree of the commit before the pass (``git worktree add --detach /tmp/before45 513c88e``).
This checkout's test files (or, with ``--tests-from COMMIT``, that commit's: the same tests before a later
move renamed the modules they import) are copied into ``<before>/tests_probe/`` and run there with that
tree's package (``python -m pytest`` from the tree's root puts its own ``uniada_sim`` first), so a case is
the same test on both sides. A test that cannot even be collected there (it imports a name the pass added)
counts as "could not run", never as held; a case the old tree accepts and that is still running after
``LIMIT_S`` (it started the long work a refusal spares) is cut there and counts as not held.

Two tables: the cases issue 45 names (its words, the test that holds each now), and this pass's own probe
(``tests/test_probe_third.py``, ``tests/test_inputs.py``) by the section of the probe it sits in.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBE = ("test_probe_third.py", "test_inputs.py")

#: (issue 45's class, the case in the issue's words, the test that checks it: file::name or a name prefix)
ISSUE_CASES = [
    ("published or cached results that can be wrong", "bench --publish replaces a 20-episode card with a 2-episode one; "
     "a different victim of the same name replaces a shipped agent's card",
     "test_bench.py::test_publishing_never_replaces_a_better_or_another_card_without_overwrite"),
    ("published or cached results that can be wrong", "drive --card rewrites a model card from one episode of another "
     "scenario; drive --json / --video replace existing files",
     "test_hardening.py::test_drive_never_replaces_a_card_from_another_road_a_smaller_run_or_an_existing_json"),
    ("published or cached results that can be wrong", "an input file replaced during a run is used under the first "
     "file's resume key", "test_hardening.py::test_an_artifact_replaced_during_a_run_is_refused_not_used_under_the_old_key"),
    ("published or cached results that can be wrong", "a scenario edited or weights replaced during a run",
     "test_hardening.py::test_a_scenario_edited_or_weights_replaced_during_a_run_are_refused_by_the_worker"),
    ("published or cached results that can be wrong", "the cache of generated perturbations ignores the scenario",
     "test_hardening.py::test_an_artifact_made_on_one_road_is_not_found_for_another"),
    ("published or cached results that can be wrong", "a self-transfer is labelled black-box",
     "test_bench.py::test_a_surrogate_with_the_victims_own_weights_is_refused_not_called_black_box"),
    ("published or cached results that can be wrong", "a surface never in view is reported as \"did not make the car fail\"",
     "test_stats.py::test_mean_intervals_are_student_t_and_one_value_has_none_and_verdicts_read_plainly"),
    ("published or cached results that can be wrong", "training_seeds.py --clean-bar accepts another agent's 1-episode "
     "drives", "test_training_seeds.py::test_the_replicas_clean_bar_on_two_ranges_goes_into_the_doc_and_the_readme"),
    ("published or cached results that can be wrong", "a killed --overwrite leaves new settings beside the old report",
     "test_output_folders.py::test_overwrite_moves_the_old_outputs_aside_before_the_new_settings_land"),
    ("writes outside the folder", "a planted link at a .partial path; a linked artifacts/ folder",
     "test_output_folders.py::test_no_writer_follows_a_planted_link_or_writes_into_a_linked_folder"),
    ("resources", "a 12 KB scenario with 120 surfaces; a surface lane the road lacks is clamped",
     "test_hardening.py::test_surfaces_are_bounded_by_the_schema_and_a_missing_lane_is_refused_not_clamped"),
    ("resources", "2-6 MB artifact files inflate to gigabytes (trace arrays; only single arrays capped)",
     "test_hardening.py::test_an_npz_of_many_arrays_is_refused_on_its_total_size_before_any_is_read"),
    ("resources", "three +smooth defences in a chain; a 200-term chain (\"File name too long\")",
     "test_hardening.py::test_defence_chains_are_bounded_in_length_and_cost"),
    ("bad input", "deeply nested JSON in artifact, texture, agent files; rows of the wrong JSON shape",
     "test_hardening.py::test_nested_or_misshapen_json_in_user_files_is_one_line"),
    ("bad input", "a lock that is a folder or holds garbage",
     "test_hardening.py::test_a_lock_that_is_a_folder_or_garbage_is_one_line"),
    ("bad input", "a key given twice takes the last value",
     "test_probe_third.py::test_cli_refuses_bad_input_in_one_line[agent-config-key-given-twice]"),
    ("the Python API", "bad seeds, NaN or negative eps, a string where a list goes, a mixed-case method; eps 0 or "
     "1e6 and 10^9 episodes", "test_inputs.py::test_the_cli_and_the_api_refuse_the_same_value_with_the_same_expectation"),
    ("the Python API", "what only a Python caller can pass",
     "test_inputs.py::test_the_api_refuses_what_only_a_python_caller_can_pass"),
    ("concurrency", "two runs that need the same perturbation both make it",
     "test_hardening.py::test_two_runs_needing_one_artifact_make_it_once"),
]


#: appended to the old tree's copy of conftest.py: a case still running after LIMIT_S was accepted (it started
#: the long work a refusal would have spared) and fails as such instead of running that work to its end
LIMIT_S = 90
CUT = f"""

import signal as _signal


@pytest.fixture(autouse=True)
def _cut_accepted_work():
    def _raise(signum, frame):
        raise TimeoutError("accepted: still running after {LIMIT_S} s (the long work started)")
    _signal.signal(_signal.SIGALRM, _raise)
    _signal.alarm({LIMIT_S})
    yield
    _signal.alarm(0)
"""


#: the old tree's run is capped at this much address space: a case that inflates a small file to gigabytes
#: there ends in a MemoryError (not held) instead of the host's OOM killer ending the whole run
CAP_GIB = 12


def _cap_memory() -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (CAP_GIB * 2**30,) * 2)


def probe_sections() -> dict[str, str]:
    """{case id: the probe's section} from the ``# -- section ---`` comments of test_probe_third.py's case list."""
    out, section = {}, None
    for line in (ROOT / "tests" / "test_probe_third.py").read_text().splitlines():
        m = re.match(r"\s*# -- (.+?) -{3,}", line)
        if m:
            section = m.group(1)
        for case in re.findall(r"id=\"([^\"]+)\"", line):
            out[case] = section
    return out


def run(tree: Path, targets: list[str], junit: Path, tests_from: str | None = None) -> dict[str, str]:
    """{file::name: passed | failed | skipped | could not run} of ``targets`` (files, or file::test) run with
    ``tree``'s package."""
    files = sorted({t.split("::")[0] for t in targets})
    if tree == ROOT:
        where, prefix = ROOT, "tests"
    else:
        dest = tree / "tests_probe"
        shutil.rmtree(dest, ignore_errors=True)
        dest.mkdir()
        for name in ("__init__.py", "conftest.py", *files):
            if tests_from:  # the tests as of that commit: module paths the old tree has
                shown = subprocess.run(["git", "show", f"{tests_from}:tests/{name}"], cwd=ROOT, capture_output=True,
                                       text=True, check=True)
                (dest / name).write_text(shown.stdout)
            else:
                shutil.copy2(ROOT / "tests" / name, dest / name)
        with open(dest / "conftest.py", "a") as fh:  # a case the old tree accepts may start hours of work
            fh.write(CUT)
        where, prefix = tree, "tests_probe"
    # whole files, narrowed by -k: a node id in a file the old tree cannot collect would stop the whole run
    names = sorted({t.split("::")[1].split("[")[0] for t in targets if "::" in t} |
                   {n for f in files if f in PROBE for n in re.findall(r"(?m)^def (test_\w+)", (ROOT / "tests" / f).read_text())})
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
                           "--continue-on-collection-errors", f"--junitxml={junit}", "-k", " or ".join(names),
                           *[f"{prefix}/{f}" for f in files]], cwd=where, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(where)},
                          preexec_fn=None if tree == ROOT else _cap_memory)
    if not junit.is_file():
        raise SystemExit(f"probe_table: pytest (exit {proc.returncode}) wrote no {junit.name}; its last output: "
                         f"{(proc.stdout + proc.stderr)[-3000:]}")
    out = {}
    for case in ET.parse(junit).getroot().iter("testcase"):
        file = case.get("classname", "").split(".")[-1] + ".py"
        status = "passed"
        for child in case:
            if child.tag in ("failure", "error"):
                status = "failed" if child.tag == "failure" else "could not run"
            elif child.tag == "skipped":
                status = "skipped"
        if case.get("name", "") == "" or case.get("classname", "").endswith(".py"):
            continue
        out[f"{file}::{case.get('name')}"] = status
    out["_summary"] = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr[-200:]
    return out


def status_of(results: dict[str, str], test: str) -> str:
    """One test's status; a parametrised test (named without its brackets) holds only if every case holds."""
    hits = [s for k, s in results.items() if k == test or k.startswith(test + "[")]
    if not hits:
        return "could not run"
    for s in ("could not run", "failed", "skipped"):
        if s in hits:
            return s if len(hits) == 1 else f"{s} ({sum(h == s for h in hits)} of {len(hits)})"
    return "held" if len(hits) == 1 else f"held ({len(hits)} of {len(hits)})"


def same_refusals() -> list[str]:
    """The table of ``tests/test_inputs.py``'s cases: each bad value through the command line and through
    ``uniada_sim.api``, with the last line each printed or raised (this checkout)."""
    import contextlib
    import importlib.util
    import io

    sys.path.insert(0, str(ROOT))
    from uniada_sim.cli_parsers import build_parser
    from uniada_sim.errors import UserError

    spec = importlib.util.spec_from_file_location("test_inputs", ROOT / "tests" / "test_inputs.py")
    cases = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cases)
    from uniada_sim import tables  # here: the module itself imports no package code at its top

    table = tables.markdown(["command line", "its last line", "API call", "the UserError"])
    for argv, _text, call, kw, value, _expected in cases.CASES:
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.suppress(SystemExit):
            build_parser().parse_args(argv)
        cli_line = err.getvalue().strip().splitlines()[-1]
        try:
            call()
            api_line = "accepted"
        except UserError as got:
            api_line = str(got)
        args = " ".join(argv)
        table.append(tables.row([f"`uniada-sim {args}`", cli_line.split(': ', 1)[-1], f"`api.{argv[0]}({kw}={value!r})`",
                                 api_line]))
    return table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", type=Path, required=True)
    p.add_argument("--tests-from", default=None, metavar="COMMIT",
                   help="take the old tree's copies of the tests from this commit (where a later move renamed the "
                        "modules they import); default: this checkout's")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    targets = [*PROBE, *sorted({t.split("[")[0] for _, _, t in ISSUE_CASES if t.split("::")[0] not in PROBE})]
    nodes = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, tree in (("before", args.before.resolve()), ("after", ROOT)):
            nodes[label] = run(tree, targets, Path(tmp) / f"{label}.xml", args.tests_from if label == "before" else None)
            print(f"{label}: {nodes[label]['_summary']}", flush=True)
    issue = [{"class": c, "case": case, "test": t, "before": status_of(nodes["before"], t),
              "after": status_of(nodes["after"], t)} for c, case, t in ISSUE_CASES]
    from uniada_sim import tables  # here: the module itself imports no package code at its top

    issue_table = tables.markdown(["class", "case (issue 45's words)", "test", "before", "after"],
                                  [[r['class'], r['case'], f"`{r['test'].split('::')[1]}`", r['before'], r['after']]
                                   for r in issue])
    print("\n" + "\n".join(issue_table))
    sections = probe_sections()
    probe: dict[str, dict] = {}
    for key in sorted(k for k in nodes["after"] if k.split("::")[0] in PROBE):
        name = key.split("::")[1]
        m = re.search(r"\[(.+)\]$", name)
        case = m.group(1) if m else ""
        if key.startswith("test_inputs.py"):
            section = "the CLI and the API refuse the same value (test_inputs.py)"
        elif name.startswith("test_api_"):
            section = "the Python API"
        elif name.startswith("test_cli_"):
            section = sections.get(case, "other")
        else:
            section = "output paths"
        row = probe.setdefault(section, {"cases": 0, "held_before": 0, "could_not_run_before": 0, "held_after": 0})
        row["cases"] += 1
        before = nodes["before"].get(key, "could not run")
        row["held_before"] += before == "passed"
        row["could_not_run_before"] += before == "could not run"
        row["held_after"] += nodes["after"][key] == "passed"
    total = {k: sum(r[k] for r in probe.values()) for k in ("cases", "held_before", "could_not_run_before", "held_after")}
    probe_table = tables.markdown(["probe section", "cases", "held before", "could not run before", "held after"],
                                  [[section, r['cases'], r['held_before'], r['could_not_run_before'], r['held_after']]
                                   for section, r in [*probe.items(), ("all", total)]], align="lrrrr")
    print("\n" + "\n".join(probe_table))
    both = same_refusals()
    print("\n" + "\n".join(both))
    if args.json:
        sys.path.insert(0, str(ROOT))
        from uniada_sim.provenance import write_result

        before = subprocess.run(["git", "-C", str(args.before), "rev-parse", "HEAD"], capture_output=True, text=True)
        command = " ".join(["python", *(f".../{Path(a).name}" if a.startswith("/") else a for a in sys.argv)])
        numbers = {"before_commit": before.stdout.strip(), "tests_from": args.tests_from, "issue_table": issue_table,
                   "probe_table": probe_table, "both_doors_table": both, "issue_cases": issue, "probe": probe,
                   "probe_total": total, "summaries": {k: v["_summary"] for k, v in nodes.items()}}
        print(f"wrote {write_result(args.json, numbers, command=command)}")
    return 0 if all(r["after"].startswith("held") for r in issue) and total["held_after"] == total["cases"] else 1


if __name__ == "__main__":
    sys.exit(main())
