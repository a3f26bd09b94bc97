"""Count the package's imports by where they sit: the layer rule, circles, and imports inside functions.

    python scripts/import_audit.py            # a summary
    python scripts/import_audit.py --list     # every function-local import without a stated reason

An import inside a function body is *justified* when it keeps ``--help`` and the torch-free tables fast (a
heavy third-party module, :data:`HEAVY`, or any import in a module that ``--help`` loads, :data:`HELP_PATH`),
when it is an optional dependency (inside ``try``), or when a comment on its line or the line above says why.
``tests/test_layers.py`` holds the counts at 0 upward imports, 0 circles and 0 unjustified local imports.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "uniada_sim"
#: third-party modules whose import costs tenths of a second or more (or pulls in CUDA / SDL / a server)
HEAVY = ("torch", "cv2", "scipy", "matplotlib", "rerun", "h5py", "gymnasium", "highway_env", "pygame", "ray",
         "stable_baselines3", "safetensors", "tqdm", "pandas", "imageio_ffmpeg", "av", "rerun_cli", "PIL", "sklearn")
#: the package's modules that ``uniada-sim [COMMAND] --help`` imports (measured with ``python -X importtime``)
HELP_PATH = ("__init__", "__main__", "entry", "cli", "cli_options", "cli_parsers", "cli_values", "errors", "inputs", "lazy", "metrics", "rerun_server",
             "attacks/__init__", "defences/__init__", "defences/options", "evaluation/__init__",
             "evaluation/conditions", "evaluation/episode_metrics", "evaluation/seeds", "bench/__init__", "bench/protocol", "commands/__init__", "commands/sweep_grid", "policies/__init__",
             "policies/train_config", "sim/__init__", "sim/config", "sim/expert_config", "sim/scenario_schema",
             "storage/__init__", "storage/datasets/__init__", "victims/__init__", "victims/model", "victims/spec")


def module_name(path: Path) -> str:
    return str(path.relative_to(ROOT).with_suffix(""))


def local_imports(path: Path):
    """(line, imported module, justified?, why) of every import statement inside a function body."""
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text)
    on_help = module_name(path) in HELP_PATH
    out = []

    def visit(node, in_function: bool, in_try: bool):
        for child in ast.iter_child_nodes(node):
            fn = isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            tr = isinstance(child, ast.Try)
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in child.names] if isinstance(child, ast.Import) else [child.module or "."]
                top = mods[0].split(".")[0]
                line = lines[child.lineno - 1]
                above = lines[child.lineno - 2].strip() if child.lineno > 1 else ""
                why = ("heavy" if top in HEAVY else "help path" if on_help else "optional" if in_try else
                       "comment" if "#" in line or above.startswith("#") else None)
                out.append((child.lineno, mods[0], why is not None, why))
            visit(child, in_function or fn, in_try or tr)

    visit(tree, False, False)
    return out


def main(argv: list[str]) -> int:
    files = sorted(ROOT.rglob("*.py"))
    rows = [(module_name(p), *r) for p in files for r in local_imports(p)]
    unjustified = [r for r in rows if not r[3]]
    by = {}
    for r in rows:
        by[r[4] or "unjustified"] = by.get(r[4] or "unjustified", 0) + 1
    print(f"{len(files)} modules, {len(rows)} imports inside functions: "
          + ", ".join(f"{k} {v}" for k, v in sorted(by.items())))
    if "--list" in argv:
        for mod, line, name, _, _ in unjustified:
            print(f"  {mod}.py:{line}: {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
