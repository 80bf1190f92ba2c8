"""Gradients through the simulator (agents.open_loop, agents.gradient_search): the memory of the
autograd graph estimated and checked before any episode is played, absurd lengths refused, and
results against a baseline that mean something when the baseline return is negative (issue 29:
`optimize open-loop --intervals 2000` without --checkpoint grew toward 55 GB; `over_baseline`
0.974 for an improvement over a negative baseline)."""

import json

import gymnasium as gym
import numpy as np
import pytest

import micropump_env  # noqa: F401
from agents import gradient_search, open_loop
from agents.gradient_search import (
    MAX_INTERVALS,
    check_gradient_memory,
    gradient_memory_terms,
    search_gradient,
)
from agents.open_loop import optimize_open_loop
from agents.ratios import improvement, over_baseline
from solvers.sem.memory import MEMORY_LIMIT_ENV, MeshTooLargeError

MIB = 2**20
MEASURED_CASE_II_MIB = 28.8  # resident memory per control interval, whole graph (docstring)


class _PlayedError(Exception):
    """An episode was about to be played: the checks before it passed."""


def _no_episode(*args, **kwargs):
    raise _PlayedError


@pytest.fixture
def no_episodes(monkeypatch):
    """Every episode of the two searches raises _PlayedError: a refusal must come before."""
    monkeypatch.setattr(open_loop, "rollout", _no_episode)
    monkeypatch.setattr(open_loop, "episode_return_and_gradient", _no_episode)
    monkeypatch.setattr(gradient_search, "episode_return_and_gradient", _no_episode)


def _control(**kwargs):
    return gym.make("PeristalticPump-v1", **kwargs).unwrapped.control


def test_the_graph_estimate_is_per_interval_times_intervals_and_pumps():
    c = _control(case="II")
    one, many = (gradient_memory_terms(c, n, False)["graph"] for n in (1, 2001))
    per = (many - one) / 2000
    # conservative against the measured growth, not far above it
    assert MEASURED_CASE_II_MIB <= per / MIB <= 1.5 * MEASURED_CASE_II_MIB
    batch = gym.make_vec("PeristalticPump-v1", num_envs=3,
                         vectorization_mode="vector_entry_point").unwrapped.control
    assert gradient_memory_terms(batch, 10, False)["graph"] == pytest.approx(
        3 * gradient_memory_terms(c, 10, False)["graph"], rel=1e-9)
    ck = gradient_memory_terms(c, 2000, True)
    assert ck["graph"] == gradient_memory_terms(c, 1, False)["graph"]  # one interval's
    assert 0 < ck["snapshots"] < 0.02 * many  # a snapshot per interval: far less than a graph


def test_open_loop_whole_graph_past_the_memory_is_refused_naming_checkpoint(
        monkeypatch, tmp_path, no_episodes):
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "2G")
    out = tmp_path / "ol"
    with pytest.raises(MeshTooLargeError, match=r"intervals=2000.*whole autograd graph.*"
                                                r"checkpoint=True \(--checkpoint") as exc:
        optimize_open_loop(str(out), intervals=2000, budget=2, progress=False)
    assert exc.value.estimate > 50 * 2**30 and exc.value.limit == 2 * 2**30
    assert not out.exists()
    with pytest.raises(_PlayedError):  # checkpointed, the same length fits: it goes on
        optimize_open_loop(str(out), intervals=2000, budget=2, progress=False,
                           checkpoint=True)


def test_absurd_lengths_are_refused(monkeypatch, tmp_path, no_episodes):
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "2G")
    with pytest.raises(MeshTooLargeError, match="intervals=1000000000"):
        optimize_open_loop(str(tmp_path / "a"), intervals=10**9, budget=2, progress=False,
                           checkpoint=True)  # the snapshots alone: 10**9 of them
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "off")  # no memory check: the stated bound still
    with pytest.raises(ValueError, match=f"at most {MAX_INTERVALS:,} an episode"):
        optimize_open_loop(str(tmp_path / "b"), intervals=10**9, budget=2, progress=False,
                           checkpoint=True)
    with pytest.raises(ValueError, match=r"periods=1000000.*at most .* \(lower periods\)"):
        search_gradient("PeristalticPump-v1", str(tmp_path / "c"), budget=2, periods=10**6,
                        env_kwargs={"case": "V"}, progress=False, checkpoint=True)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "2G")
    with pytest.raises(MeshTooLargeError, match=r"periods=200.*checkpoint=True"):
        search_gradient("PeristalticPump-v1", str(tmp_path / "d"), budget=2, periods=200,
                        env_kwargs={"case": "V"}, progress=False)
    with pytest.raises(MeshTooLargeError, match=r"lower budget"):  # the log of 10**9
        search_gradient("PeristalticPump-v1", str(tmp_path / "e"), budget=10**9,
                        env_kwargs={"case": "V"}, progress=False)
    with pytest.raises(_PlayedError):  # a length that fits goes on
        search_gradient("PeristalticPump-v1", str(tmp_path / "f"), budget=2,
                        env_kwargs={"case": "V"}, progress=False)


def test_check_gradient_memory_returns_the_estimate_when_it_fits(monkeypatch):
    c = _control(case="V")
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "off")
    assert check_gradient_memory(c, 64, False) == sum(
        gradient_memory_terms(c, 64, False).values())


# -- against a baseline ------------------------------------------------------------------------
def test_ratio_and_improvement_over_a_baseline():
    assert over_baseline(2.0, 1.0) == 2.0 and improvement(2.0, 1.0) == pytest.approx(1.0)
    # a negative baseline: the better result has the larger improvement; no ratio
    assert over_baseline(-0.1, -1.0) is None and improvement(-0.1, -1.0) == pytest.approx(0.9)
    assert improvement(-2.0, -1.0) == pytest.approx(-1.0)
    assert over_baseline(1.0, 0.0) is None and improvement(1.0, 0.0) is None
    assert over_baseline(float("nan"), 1.0) is None and improvement(1.0, float("inf")) is None


def _strict(text: str):
    def no_constant(name):
        raise AssertionError(f"{name} in the JSON")

    return json.loads(text, parse_constant=no_constant)


def test_open_loop_against_a_negative_baseline(tmp_path):
    """Three intervals of case V: the paper's wave returns -0.042 over its start-up (the
    probe's case: an improvement reported as over_baseline 0.974)."""
    out = tmp_path / "ol"
    res = optimize_open_loop(str(out), env_kwargs={"case": "V"}, intervals=3, budget=2,
                             progress=False)
    base, R = res["baseline_return"], res["return"]
    assert base < 0
    assert res["over_baseline"] is None
    assert res["improvement_over_abs_baseline"] == pytest.approx((R - base) / abs(base))
    saved = _strict((out / "actions.json").read_text())
    assert saved["over_baseline"] is None
    assert saved["improvement_over_abs_baseline"] == res["improvement_over_abs_baseline"]


def test_gradient_search_against_a_negative_baseline(tmp_path):
    res = search_gradient("PeristalticPump-v1", str(tmp_path / "g"), budget=2, K=1,
                          env_kwargs={"case": "V", "direction": 1}, progress=False)
    q0 = res["baseline_Q_over_a3omega"]
    assert q0 < 0 and res["best_over_baseline"] is None
    assert res["best_improvement_over_abs_baseline"] == pytest.approx(
        (res["best_Q_over_a3omega"] - q0) / abs(q0))


def test_episode_report_against_a_negative_baseline():
    from agents.rl import episode_report

    kw = {"case": "V", "direction": 1}
    res = episode_report("PeristalticPump-v1", kw, [0], [0.5])
    base = res["baseline_return"]
    assert base < 0 and res["over_baseline"] is None
    assert res["improvement_over_abs_baseline"] == pytest.approx((0.5 - base) / abs(base))
    assert np.isfinite(res["improvement_over_abs_baseline"])


@pytest.mark.parametrize("argv", [
    ["optimize", "open-loop", "--intervals", "2"],
    ["optimize", "gradient", "--periods", "2"],
], ids=["open-loop", "gradient"])
def test_probe_every_evaluation_failing_is_one_line_and_exit_2(argv, tmp_path, capsys):
    """Probe: a search whose every evaluation fails (a drive that throws the particles out
    of the channel) ended in a RuntimeError traceback; now one line, exit 2, the log kept."""
    pytest.importorskip("torch")
    from micropump_env.cli import main

    out = tmp_path / "run"
    assert main([*argv, "--env-kwargs", '{"case": "V", "P": 4e9}', "--budget", "2",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "evaluations failed (ParticleError" in err
    log = json.loads((out / "log.json").read_text(), parse_constant=pytest.fail)
    assert log and log[0]["reason"].startswith("ParticleError")


def test_probe_cmaes_whose_reference_drive_fails_is_one_line_and_exit_2(tmp_path, capsys):
    """Probe: CMA-ES where every evaluation fails (the paper's drive included) ended in a
    ZeroDivisionError traceback; now refused before the search, naming the failure."""
    from micropump_env.cli import main

    out = tmp_path / "run"
    assert main(["optimize", "cmaes", "--env-kwargs", '{"case": "V", "P": 4e9}', "--budget",
                 "4", "--popsize", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "the paper's drive, the reference of the search, fails" in err
    assert "ParticleError" in err and not out.exists()
