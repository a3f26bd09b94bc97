"""The package's layers: every import inside uniada_sim points to its own layer or one below.

    0  atomic, workers, stats, metrics,  foundations (import nothing of the package)
       lazy, perturb, inputs
    1  sim/                              scenario files, camera env, actions, expert, rollout
    2  storage/, provenance              recordings, perturbation artifacts, dataset loaders; where a result
                                         came from (commit, code fingerprint, packages, host)
    3  policies/                         the project's own policies: models, agents, training, cards
    4  victims/, defences/, attacks/     what is attacked, what stands in front of it, and how
    5  evaluation/                       the evaluator: seeds, conditions, online injection, replay, the closed
                                         loop, episode metrics, offline ME / SR, reliability, reports
    6  generation/                       the artifacts: universal perturbations, world textures, their pool
    7  bench/, commands/                 the bench (protocols, cards, leaderboard, checks); the workflows
                                         behind the commands (drive, compare, attack, offline, record, sweeps)
    8  viz, rerun_server, video, api     rerun logging, the --serve server, MP4s, the Python API
    9  cli, cli_options, cli_parsers,    the command line
       cli_values

No import circle either: within a layer, modules import each other one way only (every import statement
counts, those inside function bodies too), so each concept has one home that others point to.
"""
import ast
from pathlib import Path

import uniada_sim

LAYERS = {"errors": 0, "inputs": 0, "lazy": 0, "atomic": 0, "workers": 0, "stats": 0, "tables": 0, "metrics": 0, "perturb": 0, "sim": 1, "storage": 2, "provenance": 2, "policies": 3,
          "victims": 4, "defences": 4, "attacks": 4, "evaluation": 5, "generation": 6, "bench": 7, "commands": 7, "viz": 8, "rerun_server": 8, "video": 8, "api": 8,
          "cli": 9, "cli_options": 9, "cli_parsers": 9, "cli_values": 9, "entry": 9, "__main__": 9}
ROOT = Path(uniada_sim.__file__).parent


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("uniada_sim"):
            yield node.module, node.lineno
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("uniada_sim"):
                    yield a.name, node.lineno


def test_every_module_has_a_layer_and_imports_point_down():
    bad, unplaced = [], []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel == Path("__init__.py"):
            continue  # the package facade (registers the envs)
        top = rel.parts[0].removesuffix(".py")
        if top not in LAYERS:
            unplaced.append(str(rel))
            continue
        for module, line in _imports(path):
            parts = module.split(".")
            if len(parts) == 1:  # `from uniada_sim import __version__`
                continue
            target = parts[1]
            assert target in LAYERS, f"{rel}:{line} imports {module}, which has no layer"
            if LAYERS[target] > LAYERS[top]:
                bad.append(f"{rel}:{line} (layer {LAYERS[top]}) imports {module} (layer {LAYERS[target]})")
    assert not unplaced, f"modules without a layer: {unplaced}"
    assert not bad, "imports pointing up:\n" + "\n".join(bad)


def test_the_layer_check_catches_an_upward_import(tmp_path):
    fake = tmp_path / "x.py"
    fake.write_text("from uniada_sim.cli import main\n")
    assert [m for m, _ in _imports(fake)] == ["uniada_sim.cli"] and LAYERS["cli"] > LAYERS["sim"]


def _module_name(path: Path, root: Path, package: str) -> str:
    parts = [package, *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path, package: str = "uniada_sim") -> dict[str, set[str]]:
    """{module: the modules of ``package`` (its folder ``root``) it imports}. Every import statement counts,
    at the top of a file or inside a function; ``from a.b import c`` points to ``a.b.c`` when that is a
    module, else to ``a.b``; relative imports are resolved."""
    paths = {_module_name(p, root, package): p for p in sorted(root.rglob("*.py"))}
    graph = {}
    for name, path in paths.items():
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = ".".join(here[:len(here) - node.level + 1] + ([node.module] if node.module else [])) \
                    if node.level else node.module
                for a in node.names:
                    targets.add(f"{base}.{a.name}" if f"{base}.{a.name}" in paths else base)
            elif isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
        graph[name] = {t for t in targets if t in paths and t != name}
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The sets of modules that import each other in a circle (strongly connected components of more
    than one module, Tarjan), each sorted, in sorted order."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1]) if len(parts) > 1 else None


def test_no_import_circle_inside_a_layer():
    graph = import_graph(ROOT)
    assert "uniada_sim.evaluation.closed_loop" in graph and graph["uniada_sim.cli"]  # the walk saw the package
    circles = import_circles(graph)
    assert not circles, "modules importing each other in a circle (imports inside functions count):\n" + "\n".join(
        f"layer {sorted({_layer(m) for m in c}, key=str)}: " + ", ".join(
            f"{m} -> {sorted(graph[m] & set(c))}" for m in c) for c in circles)


def test_the_circle_check_finds_a_circle():
    assert import_circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}) == [["a", "b", "c"]]
    assert import_circles({"a": {"b"}, "b": {"c"}, "d": {"a", "c"}}) == []
    assert import_circles({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"c"}}) == [["a", "b"], ["c", "d"]]


def test_the_circle_check_sees_imports_inside_functions(tmp_path):
    pkg = tmp_path / "fakepkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from fakepkg.b import B\n")
    (pkg / "b.py").write_text("B = 1\n\n\ndef late():\n    from fakepkg import a\n    return a\n")
    (pkg / "sub" / "c.py").write_text("from ..a import B\nfrom . import d\n")
    (pkg / "sub" / "d.py").write_text("X = 1\n")
    graph = import_graph(pkg, "fakepkg")
    assert graph == {"fakepkg": set(), "fakepkg.a": {"fakepkg.b"}, "fakepkg.b": {"fakepkg.a"},
                     "fakepkg.sub": set(), "fakepkg.sub.c": {"fakepkg.a", "fakepkg.sub.d"}, "fakepkg.sub.d": set()}
    assert import_circles(graph) == [["fakepkg.a", "fakepkg.b"]]
    (pkg / "b.py").write_text("B = 1\n")  # the function-local import gone: no circle
    assert import_circles(import_graph(pkg, "fakepkg")) == []


def test_old_import_paths_name_the_new_homes():
    """Scripts and tests import these from where they used to live; they are the same objects."""
    from uniada_sim.commands import sweep
    from uniada_sim.evaluation import closed_loop, conditions, seeds
    from uniada_sim.sim import units

    assert closed_loop.Condition is conditions.Condition and closed_loop.MODES is conditions.MODES
    assert closed_loop.EVAL_SEED == seeds.EVAL_SEED and closed_loop.SeedOverlapError is seeds.SeedOverlapError
    assert closed_loop.check_disjoint_seeds is seeds.check_disjoint_seeds
    assert closed_loop.scenario_units is units.scenario_units
    assert sweep.ONLINE_MODES is conditions.ONLINE_MODES
    assert sweep.OFFLINE_SEED == seeds.OFFLINE_SEED


def test_imports_inside_functions_each_have_a_reason():
    """Imports sit at module top unless one keeps --help and the torch-free tables fast (a heavy third-party
    module, or any import in a module --help loads), is an optional dependency, or a comment says why
    (``scripts/import_audit.py``); a module-top import that --help would pay for shows in its time test."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("import_audit", ROOT.parent / "scripts" / "import_audit.py")
    audit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(audit)
    rows = [(audit.module_name(p), *r) for p in sorted(ROOT.rglob("*.py")) for r in audit.local_imports(p)]
    assert [f"{m}.py:{line}: {name}" for m, line, name, ok, _ in rows if not ok] == []
    assert set(audit.HELP_PATH) <= {audit.module_name(p) for p in ROOT.rglob("*.py")}  # no stale names


def test_the_help_path_of_the_import_audit_is_what_help_imports():
    """``HELP_PATH`` (where every import may stay inside functions) is exactly what ``--help`` loads of the
    package, measured with ``python -X importtime`` for the top level and every command."""
    import importlib.util
    import re
    import subprocess
    import sys

    spec = importlib.util.spec_from_file_location("import_audit", ROOT.parent / "scripts" / "import_audit.py")
    audit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(audit)
    seen = set()
    for command in ([], ["record"], ["train"], ["drive"], ["attack"], ["offline"], ["compare"], ["sweep"], ["bench"]):
        err = subprocess.run([sys.executable, "-X", "importtime", "-m", "uniada_sim", *command, "--help"],
                             capture_output=True, text=True, timeout=60).stderr
        seen |= set(re.findall(r"\|\s+(uniada_sim(?:\.\w+)*)\s*$", err, re.M))
    loaded = set()
    for name in seen:
        rel = name.removeprefix("uniada_sim").lstrip(".").replace(".", "/") or "__init__"
        loaded.add(rel if (ROOT / f"{rel}.py").is_file() else f"{rel}/__init__")
    assert loaded == set(audit.HELP_PATH) - {"__main__"}


def test_the_size_rules_hold():
    """No module over 400 lines, no sub-package over 20% of the package, at most 3 functions outside the API
    over 10 parameters (scripts/signatures.py counts them)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("signatures", ROOT.parent / "scripts" / "signatures.py")
    sig = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sig)
    assert {m: n for m, n in sig.module_lines().items() if n > sig.MAX_LINES} == {}
    assert max(sig.package_shares().values()) <= sig.MAX_SHARE
    assert len(sig.long_signatures()) <= 3, sig.long_signatures()
