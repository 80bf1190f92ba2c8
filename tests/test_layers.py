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
        (tmp_path / pkg / "__init__.py").write_text("")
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
    code = "def cmd():\n    from agents import cmaes\n    return cmaes\n"
    assert check_layers.check(_tree(tmp_path, {"micropump_env/cli.py": code})) == []
