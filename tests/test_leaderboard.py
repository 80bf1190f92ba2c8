"""The leaderboard (agents.leaderboard, `micropump leaderboard`): its statistics, how runs map
to tasks and recipes, and a table built from run folders that regenerates identically."""

import json
import os

import numpy as np
import pytest

from agents import leaderboard as lb

TINY = lb.Protocol(episodes=2, horizon=2, bootstrap=200, budgets=(128,), min_seeds=2)


def test_iqm_and_bootstrap_interval():
    x = [0.0, 1.0, 2.0, 3.0, 100.0, 4.0, 5.0, 6.0]
    assert lb.iqm(x) == pytest.approx(np.mean([2.0, 3.0, 4.0, 5.0]))  # middle 50 %
    ci = lb.bootstrap_interval(x, lb.iqm, 500, seed=1)
    assert ci == lb.bootstrap_interval(x, lb.iqm, 500, seed=1)  # seeded: reproducible
    assert ci[0] <= lb.iqm(x) <= ci[1]
    assert all(np.isnan(lb.bootstrap_interval([0.3])))  # one seed: no interval


def test_runs_map_to_tasks_by_their_arguments():
    import micropump_env

    R = micropump_env.RANDOMIZED
    assert lb.task_of("PeristalticPump-v0", {"case": "V", "randomize": R}) == \
        "PeristalticPumpRandomizedCaseV-v0"
    assert lb.task_of("PeristalticPumpRandomized-v0", {}) == "PeristalticPumpRandomized-v0"
    assert lb.task_of("PeristalticPump-v0", {}) is None  # nominal conditions: not a task
    assert lb.task_of("PeristalticPump-v0", {"randomize": {**R, "positions": 0.4}}) is None


def test_recipe_is_the_hyperparameters_without_the_budget():
    meta = {"algo": "ppo", "hyperparams": {"n_timesteps": 32768, "algo_kwargs": {
        "use_sde": True}, "policy_kwargs": {"log_std_init": 0}}}
    longer = {**meta, "hyperparams": {**meta["hyperparams"], "n_timesteps": 98304}}
    other = {**meta, "hyperparams": {**meta["hyperparams"], "policy_kwargs": {}}}
    assert lb.recipe_of(meta)["key"] == lb.recipe_of(longer)["key"]
    assert lb.recipe_of(meta)["key"] != lb.recipe_of(other)["key"]
    assert lb.recipe_of(meta)["label"].startswith("SB3 PPO gSDE (log_std_init 0)")


def _untrained_run(folder, seed: int, steps: int = 128, target: int | None = None) -> str:
    """A real SB3 training folder (an untrained PPO and its statistics) on the case II task."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import micropump_env

    kwargs = {"case": "II", "randomize": micropump_env.RANDOMIZED}
    os.makedirs(folder)
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("PeristalticPump-v0", **kwargs)]))
    PPO("MlpPolicy", venv, n_steps=64, seed=seed).save(os.path.join(folder, "model.zip"))
    venv.save(os.path.join(folder, "vecnormalize.pkl"))
    with open(os.path.join(folder, "meta.json"), "w") as f:
        json.dump({"algo": "ppo", "env_id": "PeristalticPump-v0", "env_kwargs": kwargs,
                   "seed": seed, "steps_done": steps, "steps": target or steps,
                   "hyperparams": {"policy": "MlpPolicy"}}, f)
    venv.close()
    return str(folder)


def test_table_from_run_folders_regenerates_identically(tmp_path):
    runs = [_untrained_run(tmp_path / f"ppo_s{s}", s) for s in (0, 1)]
    runs.append(_untrained_run(tmp_path / "ppo_short", 2, steps=64))  # not at a budget
    # a training under way: at a budget's steps, not at its own target (a 98k continuation)
    runs.append(_untrained_run(tmp_path / "ppo_going", 3, steps=128, target=256))
    runs.append(_untrained_run(tmp_path / "ppo_s0_copy", 0))  # a seed twice: counted once
    out = tmp_path / "board"
    table = lb.build(runs, str(out), TINY)
    md = (out / "leaderboard.md").read_text()
    task = table["tasks"]["PeristalticPumpRandomized-v0"]
    refs = task["references"]
    assert refs["random"]["normalized"] == pytest.approx(0.0)
    assert refs["cmaes"]["normalized"] == pytest.approx(1.0)
    (entry,) = task["entries"]
    assert entry["n_seeds"] == 2 and entry["seeds"] == [0, 1] and entry["budget"] == 128
    assert entry["iqm"] == pytest.approx(lb.iqm(entry["normalized"]))
    assert [s["run"] for s in table["skipped"]] == ["ppo_short", "ppo_going", "ppo_s0_copy"]
    assert "not a budget" in table["skipped"][0]["why"]
    assert "unfinished: 128 of its 256" in table["skipped"][1]["why"]
    assert "seed 0 of its entry is on the table already (ppo_s0)" in table["skipped"][2]["why"]
    stamp = {p: p.stat().st_mtime_ns for p in (out / "evaluations").iterdir()}
    lb.build(runs, str(out), TINY)  # again: the same table, from the kept evaluations
    assert (out / "leaderboard.md").read_text() == md
    assert {p: p.stat().st_mtime_ns for p in (out / "evaluations").iterdir()} == stamp
    cold = tmp_path / "cold"
    lb.build(runs, str(cold), TINY)  # and without them: replayed, deterministic
    assert (cold / "leaderboard.md").read_text() == md


def test_cli_writes_the_page_between_its_markers(tmp_path):
    from micropump_env.cli import main

    runs = [_untrained_run(tmp_path / "ppo_s0", 0)]
    page = tmp_path / "page.md"
    page.write_text("# Board\n\n<!-- leaderboard:begin -->\nold\n<!-- leaderboard:end -->\n"
                    "after\n")
    no_markers = tmp_path / "plain.md"
    no_markers.write_text("# nothing\n")
    import agents.leaderboard

    orig = agents.leaderboard.Protocol
    agents.leaderboard.Protocol = lambda: TINY
    try:
        assert main(["leaderboard", *runs, "--out", str(tmp_path / "b"), "--page",
                     str(page)]) == 0
        assert main(["leaderboard", *runs, "--out", str(tmp_path / "b"), "--page",
                     str(no_markers)]) == 2
    finally:
        agents.leaderboard.Protocol = orig
    text = page.read_text()
    assert "old" not in text and text.endswith("<!-- leaderboard:end -->\nafter\n")
    assert "| random policy" in text
