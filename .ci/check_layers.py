#!/usr/bin/env python3
"""Checks that the package layout keeps its layers (run by CI and by tests/test_layers.py).

Layers, bottom to top: ``solvers`` (generic numerics) <- ``micropump_env`` (the paper's pumps,
studies, environments) <- ``agents`` <- the console script ``micropump_env/cli/`` (a package
whose modules may import each other). Fails (exit 1, one line per finding) when

- a module of ``solvers`` imports ``micropump_env``, ``agents`` or Gymnasium;
- a module of ``micropump_env`` imports ``agents`` (the console script may, inside functions);
- any module imports ``micropump_env.cli``;
- a module imports a private (underscore) name from another module, or reads or sets a
  private attribute of an object other than ``self``/``cls`` of its own class;
- ``solvers`` holds a file or folder outside its generic numerics (``ALLOWED_IN_SOLVERS``);
- a module (``__init__`` or not) defines no literal ``__all__`` (a list or tuple of strings:
  its public names), or lists a name there that it does not define or import;
- a module imports (``from M import name``) from a module ``M`` of these packages a name that
  is not in ``M``'s ``__all__``: modules use each other's public names only (for a package
  ``M``, the names of its ``__init__``'s ``__all__``, or one of its submodules).

    python .ci/check_layers.py [ROOT]
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGES = ("solvers", "micropump_env", "agents")
ALLOWED_IN_SOLVERS = {"__init__.py", "backend.py", "delegate.py", "exact.py", "validation.py",
                      "thermal.py",
                      "io.py", "vtk.py", "plot.py", "sem", "fcm", "__pycache__"}
FORBIDDEN = {"solvers": ("micropump_env", "agents", "gymnasium"),
             "micropump_env": ("agents",), "agents": ()}
CLI = "micropump_env.cli"


def is_cli(mod: str) -> bool:
    """The console script: the package ``micropump_env.cli`` and its modules (the command
    layer and the command table), which import each other."""
    return mod == CLI or mod.startswith(CLI + ".")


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


def _bound_names(body: list[ast.stmt]) -> set[str]:
    """The names a module's top level binds (definitions, assignments, imports), also inside
    its ``if``/``try``/``with``/``for`` blocks, not inside functions or classes."""
    names: set[str] = set()
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {a.asname or a.name.split(".")[0] for a in node.names if a.name != "*"}
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign, ast.For)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
        for block in ("body", "orelse", "finalbody", "handlers"):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                inner = getattr(node, block, None)
                if isinstance(inner, list) and inner and isinstance(inner[0], ast.AST):
                    names |= _bound_names(inner if block != "handlers" else
                                          [s for h in inner for s in h.body])
    return names


def public_names(tree: ast.Module) -> tuple[list[str] | None, int]:
    """(the strings of the module's literal top-level ``__all__``, its line); (None, line)
    for an ``__all__`` that is not a literal list or tuple of strings, (None, 0) for none."""
    for node in tree.body:
        target = node.targets[0] if isinstance(node, ast.Assign) and len(node.targets) == 1 \
            else node.target if isinstance(node, ast.AnnAssign) else None
        if isinstance(target, ast.Name) and target.id == "__all__":
            v = node.value
            if isinstance(v, (ast.List, ast.Tuple)) and all(
                    isinstance(e, ast.Constant) and isinstance(e.value, str) for e in v.elts):
                return [e.value for e in v.elts], node.lineno
            return None, node.lineno
    return None, 0


def module_index(root: Path) -> dict[str, tuple[Path, ast.Module]]:
    """Every module of ``PACKAGES`` under ``root``: dotted name -> (path, parsed tree)."""
    index = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            index[module_name(root, path)] = (path, ast.parse(path.read_text(), str(path)))
    return index


def check_all(root: Path, path: Path, tree: ast.Module, index: dict) -> list[str]:
    """The module's own ``__all__``: present, literal, naming what the module binds (or, in a
    package's ``__init__``, one of its submodules)."""
    rel = path.relative_to(root)
    names, line = public_names(tree)
    if names is None:
        return [f"{rel}:{line}: __all__ is not a literal list of strings" if line else
                f"{rel}: no __all__ (a literal list of the module's public names)"]
    bound = _bound_names(tree.body)
    mod = module_name(root, path)
    return [f"{rel}:{line}: __all__ names {n}, which the module does not define or import"
            for n in names if n not in bound and not (
                path.name == "__init__.py" and f"{mod}.{n}" in index)]


def check_file(root: Path, path: Path, index: dict | None = None) -> list[str]:
    """The findings of one module; ``index`` (``module_index``) for the ``__all__`` of the
    modules it imports from (None: the file's own tree only)."""
    mod = module_name(root, path)
    top = mod.split(".")[0]
    tree = index[mod][1] if index and mod in index else ast.parse(path.read_text(), str(path))
    rel = path.relative_to(root)
    index = index or {}
    out = check_all(root, path, tree, index)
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
                if is_cli(mod) and first == "agents" and id(node) not in top_level:
                    pass  # the console script imports the agents inside its commands
                else:
                    out.append(f"{rel}:{node.lineno}: layer: {top} imports {src}")
            if (is_cli(src) and not is_cli(mod)) or (src == "micropump_env" and "cli" in names):
                out.append(f"{rel}:{node.lineno}: the console script is imported")
            for n in names:
                if _private(n):
                    out.append(f"{rel}:{node.lineno}: imports the private name {n} of {src}")
                elif n != "*" and src in index and f"{src}.{n}" not in index:
                    public = public_names(index[src][1])[0]
                    if public is None:
                        out.append(f"{rel}:{node.lineno}: imports {n} from {src}, which "
                                   "declares no __all__")
                    elif n not in public:
                        out.append(f"{rel}:{node.lineno}: imports {n} from {src}, which is "
                                   "not in its __all__")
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
    index = module_index(root)
    for path, _ in index.values():
        out += check_file(root, path, index)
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
