"""Counts the backend branches of the core: every ``if``, conditional expression and ``while``
outside ``solvers/backend.py`` and the kernel modules (``kernels*.py``) whose test asks which
array library holds the numbers (``backend.name``, ``is_torch_array``, ``isinstance(x,
np.ndarray)``, ``xp is np``, the torch constants ``_consts``, ``hasattr(x, "detach")``, ...),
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
EXEMPT = re.compile(r"(^solvers/backend\.py$|/kernels[^/]*\.py$)")
# what a test that asks for the array library reads
MARKERS = re.compile(r"backend\.name|\bbk\.name|is_torch_array|is_numpy_array|np\.ndarray|"
                     r"\bxp is (not )?np\b|_consts is|\"detach\"|requires_grad|\bnumpy\b|"
                     r"torch_rows")


def branches(path: pathlib.Path) -> list[dict]:
    """The backend branches of one file: line and the source of the test."""
    src = path.read_text()
    out = []
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.If | ast.IfExp | ast.While):
            test = ast.get_source_segment(src, node.test) or ""
            if MARKERS.search(test):
                out.append({"line": node.lineno, "test": " ".join(test.split())})
    return out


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
