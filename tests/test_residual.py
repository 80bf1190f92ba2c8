"""Residual policies over an open-loop drive (agents/residual.py)."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import micropump_env
from agents.residual import ResidualDrive, ResidualDriveVector, drive_from_spec, drive_spec
from agents.rl import drive_returns

FIXTURES = Path(__file__).resolve().parent / "fixtures"
# a copy of results/cmaes/wave-K3_caseII_400ev/best.json, the case-II CMA-ES drive
BEST = str(FIXTURES / "cmaes" / "wave-K3_caseII_400ev" / "best.json")


@pytest.fixture(scope="module")
def spec():
    return drive_spec(BEST, "PeristalticPump-v1", {})


def test_zero_residual_plays_the_drive_and_the_total_stays_bounded(spec):
    env = ResidualDrive(gym.make("PeristalticPump-v1"), spec)
    env.reset(seed=5)
    total, done = 0.0, False
    while not done:
        _, r, term, trunc, _ = env.step(np.zeros(6, dtype=np.float32))
        total += r
        done = term or trunc
    assert total == pytest.approx(drive_returns("PeristalticPump-v1", {}, BEST, [5])[0],
                                  rel=1e-12)
    env.reset(seed=0)
    for a in (np.ones(6), -np.ones(6), np.full(6, 0.5)):
        base = env.base_action()
        env.step(a.astype(np.float32))
        drive = env.unwrapped.pump.drive_override / env.unwrapped.force_bound
        assert np.allclose(drive, np.clip(base + a, -1, 1)) and np.all(np.abs(drive) <= 1)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(6, np.nan))


def test_vector_residual_equals_single(spec):
    venv = ResidualDriveVector(gym.make_vec("PeristalticPump-v1", num_envs=2), spec)
    obs, _ = venv.reset(seed=3)
    singles = [ResidualDrive(gym.make("PeristalticPump-v1"), spec) for _ in range(2)]
    sobs = [e.reset(seed=3 + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_allclose(obs, np.stack(sobs), rtol=0, atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(6):
        a = rng.uniform(-0.3, 0.3, size=(2, 6)).astype(np.float32)
        obs, r, *_ = venv.step(a)
        sr = [e.step(a[i])[1] for i, e in enumerate(singles)]
        np.testing.assert_allclose(r, sr, rtol=1e-10)


def test_drive_spec_errors(tmp_path, spec):
    with pytest.raises(ValueError, match="no such file"):
        drive_spec(str(tmp_path / "none.json"), "PeristalticPump-v1")
    bad = tmp_path / "best.json"
    bad.write_text(json.dumps({"best_x": [1.0, 0.25]}))
    with pytest.raises(ValueError, match="2 parameters"):
        drive_spec(str(bad), "PeristalticPump-v1")
    with pytest.raises(ValueError, match="scale"):
        drive_spec(BEST, "PeristalticPump-v1", scale=0)
    with pytest.raises(ValueError, match="malformed"):
        drive_from_spec({**spec, "K": "three"})
    with pytest.raises(ValueError, match="channels"):
        ResidualDrive(gym.make("PeristalticPump-v1", n_particles=4), spec)


@pytest.mark.slow
def test_train_and_evaluate_with_a_residual(tmp_path, spec):
    pytest.importorskip("stable_baselines3")
    from agents.rl import evaluate, train

    out = tmp_path / "res"
    meta = train("ppo", "PeristalticPump-v1", 128, str(out), n_envs=2, residual=spec)
    assert meta["residual"]["x"] == spec["x"]
    res = evaluate(str(out), episodes=1)
    assert res["residual_drive"] == BEST
    # an almost untrained correction: the CMA-ES drive's ~2x over the paper's drive
    assert res["over_baseline"] > 1.5


def test_shipped_residual_model_keeps_the_drives_lead(capsys):
    # results/rl/ppo-residual_caseII_32k_s0 (docs/rl.md; its model, statistics and meta.json
    # copied into tests/fixtures): measured 2.02x the paper's drive
    pytest.importorskip("stable_baselines3")
    from micropump_env.cli import main

    model = FIXTURES / "rl" / "ppo-residual_caseII_32k_s0"
    # trained on the v0 id (its meta.json): played on it, which warns that it is deprecated
    with pytest.warns(micropump_env.DeprecatedTaskWarning, match="PeristalticPump-v0 is dep"):
        assert main(["evaluate", str(model), "--episodes", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["training_steps"] == 32768 and res["over_baseline"] >= 1.8
