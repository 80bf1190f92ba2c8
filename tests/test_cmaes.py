import hashlib
import json
import os
import pickle
import shutil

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
    assert json.loads((tmp_path / "a" / "best.json").read_text())["evaluations"] == 600


def test_resume_continues_identically(tmp_path):
    full = _run(tmp_path / "full", 96)
    _run(tmp_path / "part", 48)  # stopped after 48 evaluations (6 generations)
    resumed = _run(tmp_path / "part", 96, resume=True)
    assert resumed["best_x"] == full["best_x"] and resumed["evaluations"] == 96
    log_full = json.loads((tmp_path / "full" / "log.json").read_text())
    log_res = json.loads((tmp_path / "part" / "log.json").read_text())
    assert [e["x"] for e in log_full] == [e["x"] for e in log_res]


def test_existing_results_not_overwritten_and_bad_checkpoints(tmp_path):
    _run(tmp_path / "a", 16)
    with pytest.raises(FileExistsError, match="already holds"):
        _run(tmp_path / "a", 16)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "checkpoint.pkl").write_bytes(b"not a pickle")
    with pytest.raises(CheckpointError, match="no record checkpoint.json"):
        _run(tmp_path / "b", 16, resume=True)
    # a damaged pickle under a record that names it: read, and refused as unreadable
    record = json.loads((tmp_path / "a" / "checkpoint.json").read_text())
    record.update(bytes=12, sha256=hashlib.sha256(b"not a pickle").hexdigest())
    (tmp_path / "b" / "checkpoint.json").write_text(json.dumps(record))
    with pytest.raises(CheckpointError, match="unreadable"):
        _run(tmp_path / "b", 16, resume=True)
    with pytest.raises(ValueError, match="budget=0"):
        _run(tmp_path / "c", 0)


def test_dask_and_serial_agree():
    obj = DriveObjective("PeristalticPump-v1", {}, K=1, periods=2)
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
    obj = DriveObjective("PeristalticPump-v1", {}, K=1, periods=2)
    d = obj.drive()
    r = CMAESRun(obj, d.baseline(), 0.1, d.bounds(), 8, str(tmp_path), seed=1, popsize=4)
    res = r.run(SerialEvaluator(), progress=False)
    assert res["evaluations"] == 8 and np.isfinite(res["best_score"])


def test_constant_part_gives_gear_baseline():
    obj = DriveObjective("GearPump-v1", {}, K=1, periods=2)
    x = obj.baseline()
    d = obj.drive()
    a = d.actions(x, np.linspace(0, 2 * np.pi, 9))
    np.testing.assert_allclose(a, np.tile([1.0, -1.0], (9, 1)))
    lo, hi = d.bounds()
    x2 = np.random.default_rng(1).uniform(lo, hi)
    assert np.abs(d.actions(x2, np.linspace(0, 6, 50))).max() <= x2[0] + 1e-12


def rastrigin(x):
    x = np.asarray(x)
    return {"Q_over_a3omega": -float(10 * x.size + np.sum(x**2 - 10 * np.cos(2 * np.pi * x)))}


def _bipop(tmp, n, budget, seed, resume=False):
    box = (np.full(n, -5.12), np.full(n, 5.12))
    r = CMAESRun(rastrigin, np.full(n, 3.0), 1.0, box, budget, str(tmp), seed=seed, restarts=20,
                 restart_mode="bipop")
    return r.run(SerialEvaluator(), resume=resume, progress=False)


def _runs(log):
    """(restart, regime, popsize) of each restart, in order."""
    runs = []
    for e in log:
        if not runs or runs[-1][0] != e["restart"]:
            runs.append((e["restart"], e["regime"], e["popsize"]))
    return runs


def test_bipop_uses_both_regimes_on_rastrigin(tmp_path):
    res = _bipop(tmp_path, 4, 3500, seed=1)
    log = json.loads((tmp_path / "log.json").read_text())
    runs = _runs(log)
    assert runs[0] == (0, "initial", 8) and runs[1] == (1, "large", 16)  # first restart: large
    small = [p for _, regime, p in runs if regime == "small"]
    large = [p for _, regime, p in runs if regime == "large"]
    assert small and large and set(small).isdisjoint(large)
    assert res["evaluations"] == 3500 and res["restarts_used"] == len(runs) - 1
    start = rastrigin(np.full(4, 3.0))["Q_over_a3omega"]  # -36
    assert res["best_score"] > max(start, log[0]["score"])
    assert res["best_score"] > -5  # a local optimum far better than the start
    # the regime with fewer evaluations so far is taken at each restart (the initial run counts
    # as small)
    spent = {"large": 0, "small": 0}
    for i, (restart, regime, _) in enumerate(runs):
        if i >= 2:
            assert regime == ("small" if spent["small"] < spent["large"] else "large")
        spent["large" if regime == "large" else "small"] += sum(
            1 for e in log if e["restart"] == restart)


def test_bipop_resume_continues_identically(tmp_path):
    full = _bipop(tmp_path / "full", 2, 1600, seed=2)
    log_full = json.loads((tmp_path / "full" / "log.json").read_text())
    assert "small" in {e["regime"] for e in log_full}
    first_small = next(i for i, e in enumerate(log_full) if e["regime"] == "small")
    # stopped in the middle of a generation of the first large restart, then of the small one
    cut1 = next(i for i, e in enumerate(log_full) if e["regime"] == "large") + 17
    for budget in (cut1, first_small + 5):
        _bipop(tmp_path / "part", 2, budget, seed=2, resume=budget != cut1)
        assert len(json.loads((tmp_path / "part" / "log.json").read_text())) == budget
        np.random.seed(12345)  # the run's random streams do not depend on numpy's global one
    resumed = _bipop(tmp_path / "part", 2, 1600, seed=2, resume=True)
    log_res = json.loads((tmp_path / "part" / "log.json").read_text())
    assert [e["x"] for e in log_full] == [e["x"] for e in log_res]
    assert [e["regime"] for e in log_full] == [e["regime"] for e in log_res]
    assert resumed["best_x"] == full["best_x"] and resumed["restarts_used"] == full["restarts_used"]


class NoisySphere:
    """The sphere plus Gaussian noise from a seeded generator (picklable)."""

    def __init__(self, seed, std=0.01):
        self.rng, self.std = np.random.default_rng(seed), std

    def __call__(self, x):
        f = float(np.sum((np.asarray(x) - TARGET) ** 2)) + self.std * self.rng.standard_normal()
        return {"Q_over_a3omega": -f}


def x_seeded_noisy_sphere(x):
    """A noisy-looking sphere whose noise is a function of x (the same in every process)."""
    x = np.asarray(x, dtype=float)
    noise = np.random.default_rng(np.frombuffer(x.tobytes(), dtype=np.uint32)).standard_normal()
    return {"Q_over_a3omega": -float(np.sum((x - TARGET) ** 2)) - 0.01 * noise}


def _noisy(tmp, budget, objective, resume=False, noise_handling=True):
    r = CMAESRun(objective, np.zeros(4), 0.3, (-np.ones(4), np.ones(4)), budget, str(tmp),
                 seed=3, noise_handling=noise_handling)
    return r.run(SerialEvaluator(), resume=resume, progress=False)


def test_noise_handling_on_noisy_sphere(tmp_path):
    res = _noisy(tmp_path / "a", 1000, NoisySphere(0))
    assert res["evaluations"] == 1000 and (tmp_path / "a" / "checkpoint.pkl").exists()
    log = json.loads((tmp_path / "a" / "log.json").read_text())
    assert len(log) == 1000 and any(e["reeval"] for e in log)
    per_gen = {}
    for e in log:
        per_gen.setdefault(e["generation"], []).append(e)
    # the noise was detected: later generations average several evaluations of each point
    assert max(sum(not e["reeval"] for e in es) / es[0]["popsize"]
               for es in per_gen.values()) >= 2
    true_f = float(np.sum(TARGET**2))  # at the start x0 = 0
    assert np.sum((np.array(res["mean_x"]) - TARGET) ** 2) < 0.05 * true_f
    # reproducible
    again = _noisy(tmp_path / "b", 1000, NoisySphere(0))
    again_log = json.loads((tmp_path / "b" / "log.json").read_text())
    assert [e["x"] for e in again_log] == [e["x"] for e in log]
    assert again["best_x"] == res["best_x"]
    # the same run without noise handling neither re-evaluates nor repeats
    _noisy(tmp_path / "c", 200, NoisySphere(0), noise_handling=False)
    plain = json.loads((tmp_path / "c" / "log.json").read_text())
    assert "reeval" not in plain[0] and len(plain) == 200 and plain[-1]["generation"] == 24


def test_noise_handling_resume_continues_identically(tmp_path):
    _noisy(tmp_path / "full", 700, x_seeded_noisy_sphere)
    log_full = json.loads((tmp_path / "full" / "log.json").read_text())
    assert any(e["reeval"] for e in log_full)
    for budget in (123, 401):  # stops in the middle of generations
        _noisy(tmp_path / "part", budget, x_seeded_noisy_sphere, resume=budget != 123)
        np.random.seed(budget)  # pycma's noise handler would draw from this global stream
    _noisy(tmp_path / "part", 700, x_seeded_noisy_sphere, resume=True)
    log_res = json.loads((tmp_path / "part" / "log.json").read_text())
    assert [(e["x"], e["reeval"]) for e in log_full] == [(e["x"], e["reeval"]) for e in log_res]


def test_restart_mode_checked(tmp_path):
    with pytest.raises(ValueError, match=r"restart_mode='pop'.*'ipop', 'bipop'"):
        CMAESRun(sphere, np.zeros(4), 0.3, (-np.ones(4), np.ones(4)), 16, str(tmp_path),
                 restart_mode="pop")
    _run(tmp_path / "a", 16)  # an IPOP run: a BIPOP or noise-handling resume is refused
    for kw in ({"restart_mode": "bipop"}, {"noise_handling": True}):
        r = CMAESRun(sphere, np.zeros(4), 0.3, (-np.ones(4), np.ones(4)), 32,
                     str(tmp_path / "a"), seed=3, **kw)
        with pytest.raises(CheckpointError, match="different run"):
            r.run(SerialEvaluator(), resume=True, progress=False)


class Interrupted:
    """``x_seeded_noisy_sphere``, pressing Ctrl-C at its ``at``-th call."""

    def __init__(self, at):
        self.at, self.calls = at, 0

    def __call__(self, x):
        self.calls += 1
        if self.calls == self.at:
            raise KeyboardInterrupt
        return x_seeded_noisy_sphere(x)


def test_ctrl_c_then_resume_continues_identically(tmp_path):
    _noisy(tmp_path / "full", 300, x_seeded_noisy_sphere)
    with pytest.raises(KeyboardInterrupt):
        _noisy(tmp_path / "part", 300, Interrupted(150))
    assert 0 < len(json.loads((tmp_path / "part" / "log.json").read_text())) < 150
    _noisy(tmp_path / "part", 300, x_seeded_noisy_sphere, resume=True)
    log_full = json.loads((tmp_path / "full" / "log.json").read_text())
    log_res = json.loads((tmp_path / "part" / "log.json").read_text())
    assert [e["x"] for e in log_full] == [e["x"] for e in log_res]


def test_ctrl_c_while_the_checkpoint_is_pickled_stays_a_keyboard_interrupt(tmp_path,
                                                                         monkeypatch):
    """A Ctrl-C that lands while the strategy is pickled for a checkpoint stops the run as a
    KeyboardInterrupt (exit 130 in the commands), not as an AttributeError from pycma's
    ``pickle_dumps`` (whose bare ``except`` caught it and then failed; seen in CI on the
    contract test's signal, which fires at a fixed time)."""
    real = pickle.dumps

    def interrupted(obj, *args, **kwargs):
        if type(obj).__name__ == "CMAEvolutionStrategy":
            raise KeyboardInterrupt
        return real(obj, *args, **kwargs)

    monkeypatch.setattr(pickle, "dumps", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "a", 40)


def test_power_budget_penalizes_score_not_flux():
    """A budget far below the drive's power: the true flux is kept, the score is penalized;
    a generous budget leaves the score equal to the flux."""
    base = DriveObjective("PeristalticPump-v1", {}, K=1, periods=2)
    x = base.baseline()
    free = base(x)
    tight = DriveObjective("PeristalticPump-v1", {}, K=1, periods=2,
                           power_budget=0.5 * free["mean_power"])(x)
    assert tight["Q_over_a3omega"] == free["Q_over_a3omega"]
    assert tight["within_power_budget"] is False
    # p / budget - 1 = 1: score = Q - 10 |Q|
    assert tight["score"] == pytest.approx(-9 * free["Q_over_a3omega"])
    loose = DriveObjective("PeristalticPump-v1", {}, K=1, periods=2,
                           power_budget=2 * free["mean_power"])(x)
    assert loose["within_power_budget"] is True and loose["score"] == free["Q_over_a3omega"]
    with pytest.raises(ValueError, match="power_budget"):
        DriveObjective(power_budget=0.0)


class Payload:
    """Unpickled, it makes the folder ``path``: the proof that a checkpoint's code ran."""

    def __init__(self, path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return os.mkdir, (self.path,)


def test_resume_refuses_a_planted_checkpoint_unread(tmp_path):
    """A checkpoint.pkl that its run's record does not name is refused, and never unpickled:
    in a folder the run did not mark, without a record, or with the record of another
    pickle (the library's resume and `micropump optimize cmaes --resume`, exit 2)."""
    from micropump_env.cli import main

    _run(tmp_path / "real", 16)
    marker = tmp_path / "PAYLOAD_RAN"
    payload = pickle.dumps(Payload(marker))
    argv = ["optimize", "cmaes", "--budget", "8", "--popsize", "4", "--resume", "--out"]
    run_marker = {"format": "micropump-run-v1", "kind": "cmaes", "manifest": []}
    cases = {"unmarked": (None, None), "no record": (run_marker, None),
             "another's record": (run_marker, "real")}
    for name, (mark, record) in cases.items():
        d = tmp_path / name.replace(" ", "_").replace("'", "")
        d.mkdir()
        (d / "checkpoint.pkl").write_bytes(payload)
        if mark is not None:
            (d / ".micropump-run.json").write_text(json.dumps(mark))
        if record is not None:
            shutil.copy(tmp_path / record / "checkpoint.json", d / "checkpoint.json")
        assert main(argv + [str(d)]) == 2, name
        assert not marker.exists(), name
        if record is not None:
            with pytest.raises(CheckpointError, match="its record says .*refused unread"):
                _run(d, 16, resume=True)
        else:
            with pytest.raises(CheckpointError, match="no record"):
                _run(d, 16, resume=True)
        assert (d / "checkpoint.pkl").read_bytes() == payload  # nothing written over it
    assert not marker.exists()
    # the real checkpoint with one byte changed: of the recorded size, not of its SHA-256
    flipped = tmp_path / "flipped"
    shutil.copytree(tmp_path / "real", flipped)
    data = bytearray((flipped / "checkpoint.pkl").read_bytes())
    data[-10] ^= 1
    (flipped / "checkpoint.pkl").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256 differs"):
        _run(flipped, 16, resume=True)
    # the checkpoint must be a regular file: a link to the real one is refused too
    link = tmp_path / "link"
    link.mkdir()
    (link / "checkpoint.pkl").symlink_to(tmp_path / "real" / "checkpoint.pkl")
    shutil.copy(tmp_path / "real" / "checkpoint.json", link / "checkpoint.json")
    with pytest.raises(CheckpointError, match="not a regular file"):
        _run(link, 16, resume=True)


def test_search_resume_of_its_own_run_folder(tmp_path):
    """`optimize cmaes --resume` of a run it marked and recorded: continued to the budget."""
    from agents.drive_search import search_drive

    out = tmp_path / "run"
    kw = {"K": 1, "periods": 2, "popsize": 2, "progress": False}
    search_drive("PeristalticPump-v1", str(out), SerialEvaluator(), budget=2, **kw)
    record = json.loads((out / "checkpoint.json").read_text())
    assert record["evaluations"] == 2 and record["sha256"] == hashlib.sha256(
        (out / "checkpoint.pkl").read_bytes()).hexdigest()
    res = search_drive("PeristalticPump-v1", str(out), SerialEvaluator(), budget=4,
                       resume=True, **kw)
    assert res["evaluations"] == 4
    assert len(json.loads((out / "log.json").read_text())) == 4
