import json

import numpy as np
import pytest

from agents.cmaes import CheckpointError, CMAESRun
from agents.evaluators import DaskEvaluator, DriveObjective, SerialEvaluator
from agents.waveforms import FourierDrive

TARGET = np.array([0.3, -0.2, 0.5, 0.1])


def sphere(x):
    return {"Q_over_a3omega": -float(np.sum((np.asarray(x) - TARGET) ** 2))}


def _run(tmp, budget, resume=False):
    lo, hi = -np.ones(4), np.ones(4)
    r = CMAESRun(sphere, np.zeros(4), 0.3, (lo, hi), budget, str(tmp), seed=3)
    return r.run(SerialEvaluator(), resume=resume, progress=False)


def test_cmaes_finds_known_optimum(tmp_path):
    res = _run(tmp_path / "a", 600)
    assert res["best_score"] > -1e-6
    assert np.abs(np.array(res["best_x"]) - TARGET).max() < 1e-3
    assert json.load(open(tmp_path / "a" / "best.json"))["evaluations"] == 600


def test_resume_continues_identically(tmp_path):
    full = _run(tmp_path / "full", 96)
    _run(tmp_path / "part", 48)  # stopped after 48 evaluations (6 generations)
    resumed = _run(tmp_path / "part", 96, resume=True)
    assert resumed["best_x"] == full["best_x"] and resumed["evaluations"] == 96
    log_full = json.load(open(tmp_path / "full" / "log.json"))
    log_res = json.load(open(tmp_path / "part" / "log.json"))
    assert [e["x"] for e in log_full] == [e["x"] for e in log_res]


def test_existing_results_not_overwritten_and_bad_checkpoints(tmp_path):
    _run(tmp_path / "a", 16)
    with pytest.raises(FileExistsError, match="already holds"):
        _run(tmp_path / "a", 16)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "checkpoint.pkl").write_bytes(b"not a pickle")
    with pytest.raises(CheckpointError, match="unreadable"):
        _run(tmp_path / "b", 16, resume=True)
    with pytest.raises(ValueError, match="budget=0"):
        _run(tmp_path / "c", 0)


def test_dask_and_serial_agree():
    obj = DriveObjective("PeristalticPump-v0", {}, K=1, periods=2)
    d = obj.drive()
    xs = [d.baseline(), np.clip(d.baseline() + 0.1, *d.bounds())]
    serial = SerialEvaluator().map(obj, xs)
    ev = DaskEvaluator(workers=1, processes=False)
    try:
        dask = ev.map(obj, xs)
    finally:
        ev.close()
    assert [s["Q_over_a3omega"] for s in serial] == [s["Q_over_a3omega"] for s in dask]
    assert serial[0]["Q_over_a3omega"] != serial[1]["Q_over_a3omega"]
    assert serial[0]["Q_over_a3omega"] > 0.3  # the baseline pumps


def test_fourier_drive_respects_bound_and_reproduces_baseline():
    d = FourierDrive(6, K=3)
    rng = np.random.default_rng(0)
    lo, hi = d.bounds()
    x = rng.uniform(lo, hi)
    a = d.actions(x, np.linspace(0, 2 * np.pi, 100))
    assert np.abs(a).max() <= x[0] + 1e-12
    tau = np.linspace(0, 2 * np.pi, 7)
    base = d.actions(d.baseline(), tau)
    np.testing.assert_allclose(base, -np.sin(tau[:, None] + np.arange(6) * np.pi / 2),
                               atol=1e-12)


def test_cmaes_end_to_end_on_env(tmp_path):
    obj = DriveObjective("PeristalticPump-v0", {}, K=1, periods=2)
    d = obj.drive()
    r = CMAESRun(obj, d.baseline(), 0.1, d.bounds(), 8, str(tmp_path), seed=1, popsize=4)
    res = r.run(SerialEvaluator(), progress=False)
    assert res["evaluations"] == 8 and np.isfinite(res["best_score"])


def test_constant_part_gives_gear_baseline():
    obj = DriveObjective("GearPump-v0", {}, K=1, periods=2)
    x = obj.baseline()
    d = obj.drive()
    a = d.actions(x, np.linspace(0, 2 * np.pi, 9))
    np.testing.assert_allclose(a, np.tile([1.0, -1.0], (9, 1)))
    lo, hi = d.bounds()
    x2 = np.random.default_rng(1).uniform(lo, hi)
    assert np.abs(d.actions(x2, np.linspace(0, 6, 50))).max() <= x2[0] + 1e-12
