"""The package's size rules, counted: modules over 400 lines, sub-packages over 20% of the package, and functions
that take more than 10 parameters outside the API (``uniada_sim/api.py`` and the attack classes' constructors,
whose keyword arguments are the documented hyperparameters).

    python scripts/signatures.py          # the counts; tests/test_layers.py holds them

``self`` / ``cls`` do not count; ``*args`` and ``**kwargs`` count one each.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "uniada_sim"
MAX_LINES, MAX_SHARE, MAX_PARAMS = 400, 0.20, 10


def _is_api(path: Path, name: str) -> bool:
    rel = path.relative_to(ROOT).as_posix()
    return rel == "api.py" or (rel.startswith("attacks/") and name == "__init__")


def long_signatures() -> list[tuple[int, str, str]]:
    """(parameters, module, function) of every non-API function over :data:`MAX_PARAMS`, most first."""
    out = []
    for path in sorted(ROOT.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _is_api(path, node.name):
                a = node.args
                names = [x.arg for x in a.posonlyargs + a.args]
                n = len(names) + len(a.kwonlyargs) + bool(a.vararg) + bool(a.kwarg) - (names[:1] in (["self"], ["cls"]))
                if n > MAX_PARAMS:
                    out.append((n, path.relative_to(ROOT).as_posix(), node.name))
    return sorted(out, reverse=True)


def module_lines() -> dict[str, int]:
    return {p.relative_to(ROOT).as_posix(): len(p.read_text().splitlines()) for p in sorted(ROOT.rglob("*.py"))}


def package_shares() -> dict[str, float]:
    """Each sub-package's share of the package's lines."""
    lines = module_lines()
    total = sum(lines.values())
    shares: dict[str, int] = {}
    for mod, n in lines.items():
        if "/" in mod:
            shares[mod.split("/")[0]] = shares.get(mod.split("/")[0], 0) + n
    return {k: v / total for k, v in sorted(shares.items(), key=lambda kv: -kv[1])}


def main() -> int:
    lines = module_lines()
    big = {m: n for m, n in lines.items() if n > MAX_LINES}
    top = max(lines, key=lines.get)
    print(f"{len(lines)} modules, {sum(lines.values())} lines; the longest: {top} ({lines[top]}); over {MAX_LINES}: "
          + (", ".join(f"{m} ({n})" for m, n in big.items()) or "none"))
    print("sub-packages: " + ", ".join(f"{k} {v:.0%}" for k, v in package_shares().items()))
    sigs = long_signatures()
    print(f"{len(sigs)} non-API functions over {MAX_PARAMS} parameters: "
          + ", ".join(f"{m}:{f} ({n})" for n, m, f in sigs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
