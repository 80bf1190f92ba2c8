"""The layer checker (.ci/check_layers.py): the repository passes it, and each rule fires on a
tree that breaks it."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("check_layers", ROOT / ".ci" / "check_layers.py")
check_layers = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check_layers)


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for pkg in check_layers.PACKAGES:
        (tmp_path / pkg).mkdir(parents=True, exist_ok=True)
        (tmp_path / pkg / "__init__.py").write_text("__all__ = []\n")
    for name, text in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return tmp_path


def test_repository_keeps_its_layers():
    assert check_layers.check(ROOT) == []


@pytest.mark.parametrize("files, match", [
    ({"solvers/sem/x.py": "from micropump_env import pumps\n"}, "layer: solvers imports"),
    ({"solvers/fcm/x.py": "import gymnasium\n"}, "layer: solvers imports gymnasium"),
    ({"micropump_env/x.py": "from agents import cmaes\n"}, "layer: micropump_env imports"),
    ({"micropump_env/cli.py": "from agents import cmaes\n"}, "layer: micropump_env imports"),
    ({"agents/x.py": "from micropump_env.cli import main\n"}, "console script is imported"),
    ({"agents/x.py": "from .y import _helper\n"}, "private name _helper"),
    ({"agents/x.py": "def f(sim):\n    return sim._V_prev\n"}, "private attribute ._V_prev"),
    ({"agents/x.py": "def f(sim):\n    sim._V_prev = 1\n"}, "private attribute ._V_prev"),
    ({"solvers/pumps.py": "X = 1\n"}, "solvers/pumps.py: not generic numerics"),
])
def test_each_rule_fires(tmp_path, files, match):
    problems = check_layers.check(_tree(tmp_path, files))
    assert any(match in p for p in problems), problems


def test_cli_may_import_agents_inside_commands(tmp_path):
    code = "__all__ = ['cmd']\n\n\ndef cmd():\n    from agents import cmaes\n    return cmaes\n"
    files = {"micropump_env/cli.py": code, "agents/cmaes.py": "__all__ = []\n"}
    assert check_layers.check(_tree(tmp_path, files)) == []


# a module y with a public f and a g it keeps out of its __all__; a package p re-exporting f
PUBLIC = {"agents/y.py": "__all__ = ['f']\n\n\ndef f():\n    pass\n\n\ndef g():\n    pass\n",
          "agents/p/__init__.py": "from ..y import f\n\n__all__ = ['f']\n",
          "agents/p/sub.py": "__all__ = []\n"}


@pytest.mark.parametrize("files, match", [
    ({"agents/x.py": "from .y import g\n\n__all__ = []\n"},
     "agents/x.py:1: imports g from agents.y, which is not in its __all__"),
    ({"micropump_env/x.py": "from agents.y import g\n\n__all__ = []\n"},
     "imports g from agents.y, which is not in its __all__"),
    ({"agents/x.py": "def h():\n    from .y import g\n    return g\n\n\n__all__ = ['h']\n"},
     "agents/x.py:2: imports g from agents.y, which is not in its __all__"),
    ({"agents/x.py": "from .p import g\n\n__all__ = []\n"},
     "imports g from agents.p, which is not in its __all__"),
    ({"agents/z.py": "def f():\n    pass\n", "agents/x.py": "from .z import f\n\n__all__ = []\n"},
     "imports f from agents.z, which declares no __all__"),
    ({"agents/z.py": "def f():\n    pass\n"}, "agents/z.py: no __all__"),
    ({"agents/z.py": "__all__ = ['f', 'g']\n\n\ndef f():\n    pass\n"},
     "__all__ names g, which the module does not define"),
    ({"agents/z.py": "__all__ = sorted(['f'])\n\n\ndef f():\n    pass\n"},
     "agents/z.py:1: __all__ is not a literal list of strings"),
])
def test_public_names_rules_fire(tmp_path, files, match):
    problems = check_layers.check(_tree(tmp_path, {**PUBLIC, **files}))
    assert any(match in p for p in problems), problems


def test_public_names_imports_pass(tmp_path):
    code = ("from agents import p\nfrom agents.p import f, sub\nfrom .y import f as f2\n\n"
            "__all__ = ['f2', 'p', 'sub']\n")
    assert check_layers.check(_tree(tmp_path, {**PUBLIC, "agents/x.py": code})) == []


def _import_cycles(folder) -> list:
    """The cycles of the imports between the modules of one package folder (``from .m
    import``, also inside functions: a lazy import hides a cycle, it does not break it)."""
    import ast
    from pathlib import Path

    graph = {}
    for p in Path(folder).glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                deps |= ({node.module.split(".")[0]} if node.module
                         else {a.name for a in node.names})
        graph[p.stem] = deps
    found, state = [], {}

    def visit(n, path):
        state[n] = "open"
        for d in sorted(graph[n] & graph.keys()):
            if state.get(d) == "open":
                found.append(path[path.index(d):] + [d])
            elif d not in state:
                visit(d, [*path, d])
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    return found


@pytest.mark.parametrize("package", ["solvers/sem", "solvers/fcm", "micropump_env/pumps",
                                     "micropump_env/cli"])
def test_no_import_cycle_inside_a_package(package):
    """The probe found mesh -> memory -> stokes -> fast_diag -> operators -> mesh (memory
    imported the solver for two sizes): the sizes live with the memory estimate now."""
    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    assert _import_cycles(os.path.join(root, package)) == []
