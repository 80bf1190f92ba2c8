#!/usr/bin/env python3
"""Checks that the package layout keeps its layers (run by CI and by tests/test_layers.py).

Layers, bottom to top: ``solvers`` (generic numerics) <- ``micropump_env`` (the paper's pumps,
studies, environments) <- ``agents`` <- the console script ``micropump_env/cli.py``. Fails
(exit 1, one line per finding) when

- a module of ``solvers`` imports ``micropump_env``, ``agents`` or Gymnasium;
- a module of ``micropump_env`` imports ``agents`` (the console script may, inside functions);
- any module imports ``micropump_env.cli``;
- a module imports a private (underscore) name from another module, or reads or sets a
  private attribute of an object other than ``self``/``cls`` of its own class;
- ``solvers`` holds a file or folder outside its generic numerics (``ALLOWED_IN_SOLVERS``).

    python .ci/check_layers.py [ROOT]
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGES = ("solvers", "micropump_env", "agents")
ALLOWED_IN_SOLVERS = {"__init__.py", "exact.py", "validation.py", "thermal.py", "io.py", "vtk.py",
                      "plot.py", "sem", "fcm", "__pycache__"}
FORBIDDEN = {"solvers": ("micropump_env", "agents", "gymnasium"),
             "micropump_env": ("agents",), "agents": ()}
CLI = "micropump_env.cli"


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def resolve(mod: str, node: ast.ImportFrom, is_pkg: bool) -> str:
    """The absolute module an ``ImportFrom`` names."""
    if not node.level:
        return node.module or ""
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def check_file(root: Path, path: Path) -> list[str]:
    mod = module_name(root, path)
    top = mod.split(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    rel = path.relative_to(root)
    out = []
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        targets: list[tuple[str, list[str]]] = []
        if isinstance(node, ast.Import):
            targets = [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            src = resolve(mod, node, path.name == "__init__.py")
            targets = [(src, [a.name for a in node.names])]
            if node.module == "__future__":
                continue
        for src, names in targets:
            first = src.split(".")[0]
            if first in FORBIDDEN.get(top, ()):
                if mod == CLI and first == "agents" and id(node) not in top_level:
                    pass  # the console script imports the agents inside its commands
                else:
                    out.append(f"{rel}:{node.lineno}: layer: {top} imports {src}")
            if src == CLI or (src == "micropump_env" and "cli" in names):
                out.append(f"{rel}:{node.lineno}: the console script is imported")
            for n in names:
                if _private(n):
                    out.append(f"{rel}:{node.lineno}: imports the private name {n} of {src}")
        if isinstance(node, ast.Attribute) and _private(node.attr):
            owner = node.value
            if not (isinstance(owner, ast.Name) and owner.id in ("self", "cls")) and not (
                    isinstance(owner, ast.Call) and isinstance(owner.func, ast.Name)
                    and owner.func.id == "super"):
                out.append(f"{rel}:{node.lineno}: private attribute .{node.attr} of another "
                           "object")
    return out


def check(root: Path) -> list[str]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            out += check_file(root, path)
    for entry in sorted((root / "solvers").iterdir()):
        if entry.name not in ALLOWED_IN_SOLVERS:
            out.append(f"solvers/{entry.name}: not generic numerics (allowed: "
                       f"{', '.join(sorted(ALLOWED_IN_SOLVERS - {'__pycache__'}))}); pumps, "
                       "studies and environments live in micropump_env/")
    return out


def main(argv: list[str]) -> int:
    root = Path(argv[1] if len(argv) > 1 else Path(__file__).resolve().parents[1])
    problems = check(root)
    for p in problems:
        print(p)
    print(f"check_layers: {len(problems)} problem(s)" if problems else "check_layers: ok")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
