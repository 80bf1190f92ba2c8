import csv
import json
from pathlib import Path

import numpy as np
import pytest

from agents.evaluators import DriveObjective
from agents.rl import drive_returns
from agents.sweep import parse_grid
from micropump_env.cli import main


def test_optimize_cmaes_json_and_no_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["optimize", "cmaes", "--env", "PeristalticPump-v1", "--budget", "4", "--popsize",
            "4", "--out", str(out), "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["best_over_baseline"] > 0 and (out / "best.json").exists()
    assert (out / "convergence.png").exists() and (out / "best_vs_baseline.png").exists()
    assert main(argv) == 2  # existing result is not overwritten
    assert "already holds" in capsys.readouterr().err


def test_optimize_cmaes_power_budget_and_fourier_space(tmp_path, capsys):
    out = tmp_path / "pb"
    argv = ["optimize", "cmaes", "--budget", "4", "--popsize", "4", "--space", "fourier",
            "--power-budget", "0.5", "--out", str(out), "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["space"] == "fourier" and isinstance(res["within_power_budget"], bool)
    log = json.loads(Path(out / "log.json").read_text())
    # the penalized score ranks; the true flux is kept beside it
    assert all("Q_over_a3omega" in r and r["score"] <= r["Q_over_a3omega"] + 1e-12
               for r in log)
    over = [r for r in log if not r["within_power_budget"]]
    assert over and all(r["score"] < r["Q_over_a3omega"] for r in over)
    # the printed ratio is that of the true flux of the reported drive
    best = json.loads(Path(out / "best.json").read_text())
    assert res["best_Q_over_a3omega"] == best["reported_evaluation"]["Q_over_a3omega"]
    # best.json records its space, so evaluations rebuild the drive without being told it;
    # no --env: the default is the current id, PeristalticPump-v1 (never a deprecated one)
    assert best["search"] == {"env": "PeristalticPump-v1", "K": 1, "space": "fourier"}
    assert np.isfinite(drive_returns("PeristalticPump-v1", {}, str(out / "best.json"), [0])[0])


def test_shipped_drives_match_their_recorded_space():
    # the CMA-ES results shipped in results/cmaes (results/manifest.json)
    recorded = [p for p in (Path(__file__).resolve().parents[1] / "results" / "cmaes").glob(
        "*/best.json") if "search" in json.loads(p.read_text())]
    assert recorded  # the gear's search at least
    for path in recorded:
        best = json.loads(path.read_text())
        s = best["search"]
        dim = DriveObjective(s["env"], K=s["K"], space=s["space"]).drive().dim
        assert len(best.get("reported_x", best["best_x"])) == dim, path


@pytest.mark.parametrize("argv, match", [
    (["optimize", "cmaes", "--env", "Nope-v0", "--budget", "4"], "valid ids"),
    (["optimize", "cmaes", "--budget", "0"], "--budget 0"),
    (["optimize", "cmaes", "--budget", "4", "--power-budget", "-1"], "--power-budget -1"),
    (["optimize", "cmaes", "--env", "GearPump-v1", "--space", "wave"], "--space 'wave'"),
    (["sweep", "--grid", "W3"], "expected NAME=v1"),
])
def test_bad_agent_inputs(argv, match, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path / "o")]) == 2
    assert match in capsys.readouterr().err


def test_sweep_writes_csv(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", "--grid", "W3=4,6", "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [float(r["W3"]) for r in rows] == [4.0, 6.0]
    assert all(float(r["Q_over_a3omega"]) > 0 for r in rows) and (out / "sweep.png").exists()


def test_parse_grid():
    assert parse_grid(["nu=1,10", "W3=4"]) == {"nu": [1.0, 10.0], "W3": [4.0]}
