import json
import sys

import pytest

from micropump_env.cli import main


def test_validate_poiseuille_json(capsys):
    assert main(["validate", "poiseuille", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["slit_max_rel_error"] < 1e-6 and out["duct_max_rel_error"] < 1e-6


def test_mesh_lobed_plot(tmp_path, capsys):
    f = tmp_path / "lobed.png"
    assert main(["mesh", "lobed", "--plot", str(f), "--N", "4", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert f.stat().st_size > 10_000 and info["volume_rel_error"] < 1e-8


@pytest.mark.parametrize("argv", [[], ["validate"], ["mesh"]])
def test_help_and_missing_subcommand(argv, capsys):
    with pytest.raises(SystemExit):
        main(argv + ["--help"])
    assert "usage" in capsys.readouterr().out


def test_bad_cavity_is_a_clear_error(capsys):
    assert main(["mesh", "lobed", "--cavity", "9.5", "0", "1"]) == 2
    assert "does not cross" in capsys.readouterr().err


def test_parser_choices_are_the_agents():
    """The console script reads the agents' choices from them, only when a value is checked
    (building the parser imports no agent: below)."""
    from agents.cmaes import RESTART_MODES
    from agents.evaluators import EVALUATORS
    from agents.rl import VEC_ENVS
    from agents.waveforms import SPACES
    from micropump_env.cli import options

    assert tuple(options.RESTART_MODES) == RESTART_MODES and tuple(options.SPACES) == SPACES
    assert tuple(options.EVALUATORS) == EVALUATORS and tuple(options.VEC_ENVS) == VEC_ENVS
    assert tuple(options.AUTO_SPACES) == ("auto", *SPACES)


def test_help_imports_no_agent():
    import subprocess

    code = ("import sys; from micropump_env.cli import build_parser; build_parser(); "
            "print(any(m == 'agents' or m.startswith('agents.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
