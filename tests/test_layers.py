"""The package's layers: every import inside uniada_sim points to its own layer or one below.

    0  atomic, workers, stats, metrics,  foundations (import nothing of the package)
       perturb
    1  sim/                              scenario files, camera env, actions, expert, rollout
    2  storage/                          recordings, perturbation artifacts, dataset loaders
    3  policies/                         the project's own policies: models, agents, training, cards
    4  victims/, attacks/                what is attacked, and how
    5  evaluation/                       offline ME / SR, online injection, the closed loop, reports
    6  viz, video                        rerun logging, MP4s
    7  cli, cli_options                  the command line
"""
import ast
from pathlib import Path

import uniada_sim

LAYERS = {"errors": 0, "atomic": 0, "workers": 0, "stats": 0, "metrics": 0, "perturb": 0, "sim": 1, "storage": 2, "policies": 3,
          "victims": 4, "attacks": 4, "evaluation": 5, "viz": 6, "video": 6, "cli": 7, "cli_options": 7}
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
