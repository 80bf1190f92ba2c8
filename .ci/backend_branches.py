"""Counts the backend branches of the core: every ``if``, conditional expression and ``while``
outside ``solvers/backend.py`` and the kernel modules (``kernels*.py``) whose test asks which
array library holds the numbers (``backend.name``, ``is_torch_array``, ``isinstance(x,
np.ndarray)``, ``xp is np``, ``hasattr(x, "detach")``, ``requires_grad``, or a name bound to
such a test, e.g. ``numpy = bk.name == "numpy"``),
in the packages ``solvers`` and ``micropump_env``. Prints JSON: the total and each branch's
place and test; ``--max N`` exits 1 when there are more than N.

    python .ci/backend_branches.py [--max N]
"""

from __future__ import annotations

import argparse
import ast
import json
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("solvers", "micropump_env")
# a conversion of containers to plain values, not a choice of array library
CONVERSION = re.compile(r"list \| tuple \| np\.ndarray")
EXEMPT = re.compile(r"(^solvers/backend\.py$|/kernels[^/]*\.py$)")
# what a test that asks for the array library reads
MARKERS = re.compile(r"backend\.name|\bbk\.name|is_torch_array|is_numpy_array|np\.ndarray|"
                     r"\bxp is (not )?np\b|_consts is|\"detach\"|requires_grad|\bsupports\(|"
                     r"backend(\s*|\.get\(\"backend\", \"numpy\"\)\s*)[!=]= \"numpy\"")


def branches(path: pathlib.Path) -> list[dict]:
    """The backend branches of one file: line and the source of the test."""
    src = path.read_text()
    seg = lambda node: ast.get_source_segment(src, node) or ""  # noqa: E731
    out = []

    def visit(scope: ast.AST, flags: frozenset) -> None:
        # names this function binds to such a test (``numpy = bk.name == "numpy"``) mark the
        # tests that read them
        own = {t.id for node in _own_nodes(scope) if isinstance(node, ast.Assign)
               and MARKERS.search(seg(node.value)) and not isinstance(node.value, ast.Call)
               for t in node.targets if isinstance(t, ast.Name)}
        flags = flags | own
        named = re.compile(r"\b(" + "|".join(map(re.escape, sorted(flags))) + r")\b") \
            if flags else None
        for node in _own_nodes(scope):
            if isinstance(node, ast.If | ast.IfExp | ast.While):
                test = seg(node.test)
                if (MARKERS.search(test) and not CONVERSION.search(test)) or (
                        named is not None and named.search(test)):
                    out.append({"line": node.lineno, "test": " ".join(test.split())})
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda) \
                    and node is not scope:
                visit(node, frozenset())

    visit(ast.parse(src), frozenset())
    return sorted(out, key=lambda b: b["line"])


def _own_nodes(scope: ast.AST):
    """The nodes of ``scope`` outside the functions it defines (those included, not their
    bodies)."""
    stack = list(ast.iter_child_nodes(scope))
    while stack:
        node = stack.pop()
        yield node
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            stack.extend(ast.iter_child_nodes(node))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max", type=int, default=None, help="exit 1 above this many")
    a = ap.parse_args()
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if EXEMPT.search(rel):
                continue
            b = branches(path)
            if b:
                found[rel] = b
    total = sum(len(b) for b in found.values())
    print(json.dumps({"total": total, "per_file": {k: len(v) for k, v in found.items()},
                      "branches": found}, indent=1))
    if a.max is not None and total > a.max:
        sys.exit(1)


if __name__ == "__main__":
    main()
