"""The leaderboard (agents.leaderboard, `micropump leaderboard`): its statistics, how runs map
to tasks and recipes, and a table built from run folders that regenerates identically."""

import json
import os

import numpy as np
import pytest

from agents import leaderboard as lb
from agents.policy_files import write_statistics
from solvers.io import sha256_file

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
    assert lb.task_of("PeristalticPump-v1", {"case": "V", "randomize": R}) == \
        "PeristalticPumpRandomizedCaseV-v0"
    assert lb.task_of("PeristalticPumpRandomized-v0", {}) == "PeristalticPumpRandomized-v0"
    assert lb.task_of("PeristalticPump-v1", {}) is None  # nominal conditions: not a task
    assert lb.task_of("PeristalticPump-v1", {"randomize": {**R, "positions": 0.4}}) is None


def test_a_v1_id_and_its_v0_id_share_their_reference_evaluations(tmp_path):
    """PeristalticPump-v1 and its deprecated v0 id make the same environment: their reference
    returns (the task pages') are one evaluation, played on v1 (no deprecation warning, which
    pyproject.toml makes an error) and stored under the v0 id's name and key, where the v0
    ids' evaluations were stored before v1 existed, so that those are reused."""
    v0, v1 = "PeristalticPump-v0", "PeristalticPump-v1"
    assert lb.reference_ids(v1) == lb.reference_ids(v0) == (v1, v0)
    assert lb.reference_ids("PeristalticPumpCaseV-v0") == ("PeristalticPumpCaseV-v0",) * 2
    assert lb.VARIANT_DRIVES[v1] == lb.VARIANT_DRIVES[v0]
    cache = tmp_path / "evaluations"
    refs = lb.variant_references([v1], TINY, str(cache))
    assert sorted(os.listdir(cache)) == sorted(f"reference_{v0}_{n}.json" for n in lb.REFERENCES)
    assert set(refs[v1]) == {lb.REFERENCE_LABELS[n] for n in lb.REFERENCES}  # the CMA-ES drive too
    stamp = {p: p.stat().st_mtime_ns for p in cache.iterdir()}
    both = lb.variant_references([v0, v1], TINY, str(cache))
    assert both[v0] == both[v1] == refs[v1]
    assert {p: p.stat().st_mtime_ns for p in cache.iterdir()} == stamp  # nothing replayed


def test_recipe_is_the_hyperparameters_without_the_budget():
    meta = {"algo": "ppo", "hyperparams": {"n_timesteps": 32768, "algo_kwargs": {
        "use_sde": True}, "policy_kwargs": {"log_std_init": 0}}}
    longer = {**meta, "hyperparams": {**meta["hyperparams"], "n_timesteps": 98304}}
    other = {**meta, "hyperparams": {**meta["hyperparams"], "policy_kwargs": {}}}
    assert lb.recipe_of(meta)["key"] == lb.recipe_of(longer)["key"]
    assert lb.recipe_of(meta)["key"] != lb.recipe_of(other)["key"]
    assert lb.recipe_of(meta)["label"].startswith("SB3 PPO gSDE (log_std_init 0)")


def _untrained_run(folder, seed: int, steps: int = 128, target: int | None = None,
                   n_steps: int = 64) -> str:
    """A real SB3 training folder (an untrained PPO and its statistics) on the case II task."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import micropump_env

    kwargs = {"case": "II", "randomize": micropump_env.RANDOMIZED}
    os.makedirs(folder)
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("PeristalticPump-v1", **kwargs)]))
    model = PPO("MlpPolicy", venv, n_steps=n_steps, seed=seed)
    model.num_timesteps = steps  # the leaderboard checks steps_done against the model's
    model.save(os.path.join(folder, "model.zip"))
    venv.save(os.path.join(folder, "vecnormalize.pkl"))
    write_statistics(venv, os.path.join(folder, "vecnormalize.json"))
    saved = {"files": {n: sha256_file(os.path.join(folder, n))  # the record training writes
                       for n in ("model.zip", "vecnormalize.pkl", "vecnormalize.json")}}
    with open(os.path.join(folder, "meta.json"), "w") as f:
        json.dump({"algo": "ppo", "env_id": "PeristalticPump-v1", "env_kwargs": kwargs,
                   "seed": seed, "steps_done": steps, "steps": target or steps,
                   "hyperparams": {"policy": "MlpPolicy"}, "saved": saved}, f)
    venv.close()
    return str(folder)


def test_table_from_run_folders_regenerates_identically(tmp_path):
    runs = [_untrained_run(tmp_path / f"ppo_s{s}", s) for s in (0, 1)]
    # under the budget: placed at it (at most 128 steps), beside the runs that took 128
    runs.append(_untrained_run(tmp_path / "ppo_short", 2, steps=64))
    runs.append(_untrained_run(tmp_path / "ppo_long", 4, steps=256))  # over every budget
    # a training under way: at a budget's steps, not at its own target (a 98k continuation)
    runs.append(_untrained_run(tmp_path / "ppo_going", 3, steps=128, target=256))
    # a second run of seed 0 (another model: its n_steps differ): a seed counted once
    runs.append(_untrained_run(tmp_path / "ppo_s0_copy", 0, n_steps=128))
    out = tmp_path / "board"
    table = lb.build(runs, str(out), TINY)
    md = (out / "leaderboard.md").read_text()
    task = table["tasks"]["PeristalticPumpRandomized-v0"]
    refs = task["references"]
    assert refs["random"]["normalized"] == pytest.approx(0.0)
    assert refs["cmaes"]["normalized"] == pytest.approx(1.0)
    (entry,) = task["entries"]
    assert entry["n_seeds"] == 3 and entry["seeds"] == [0, 1, 2] and entry["budget"] == 128
    assert entry["steps"] == [128, 128, 64]
    assert [i["backward_passes"] for i in entry["interaction"]] == [0, 0, 0]  # model-free
    assert entry["iqm"] == pytest.approx(lb.iqm(entry["normalized"]))
    assert [s["run"] for s in table["skipped"]] == ["ppo_long", "ppo_going", "ppo_s0_copy"]
    assert table["skipped"][0]["why"] == ("256 steps of interaction: over every budget of the "
                                          "protocol (at most 128 steps)")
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


def _copy_run(src: str, dst, **meta_changes) -> str:
    """A copy of a run folder, its meta.json changed (a key set to None is removed)."""
    import shutil

    shutil.copytree(src, dst)
    meta = json.loads((dst / "meta.json").read_text())
    meta.update(meta_changes)
    meta = {k: v for k, v in meta.items() if v is not None}
    (dst / "meta.json").write_text(json.dumps(meta))
    return str(dst)


def test_copies_with_an_edited_or_missing_seed_count_once(tmp_path):
    """issue 29: copies of a run with its seed edited or removed were counted as more seeds
    (IQM 0.7513 -> 0.7932); each is refused with the reason, the entry keeps its two runs."""
    runs = [_untrained_run(tmp_path / f"ppo_s{s}", s) for s in (0, 1)]
    honest = lb.build(runs, str(tmp_path / "honest"), TINY)
    runs += [_copy_run(runs[0], tmp_path / "ppo_s7", seed=7),  # the seed edited
             _copy_run(runs[0], tmp_path / "ppo_nos", seed=None),  # no seed
             _copy_run(runs[1], tmp_path / "ppo_s1_again")]  # the same model, the same seed
    table = lb.build(runs, str(tmp_path / "board"), TINY)
    (entry,) = table["tasks"]["PeristalticPumpRandomized-v0"]["entries"]
    (before,) = honest["tasks"]["PeristalticPumpRandomized-v0"]["entries"]
    assert entry["runs"] == ["ppo_s0", "ppo_s1"] and entry["seeds"] == [0, 1]
    assert entry["iqm"] == before["iqm"]
    assert len(set(entry["models"])) == 2  # each seed identified by its model's hash
    why = {s["run"]: s["why"] for s in table["skipped"]}
    assert "ppo_s7" in why and "trained with seed 0 (an edited seed)" in why["ppo_s7"]
    assert "meta.json records no seed" in why["ppo_nos"]
    assert "the same model" in why["ppo_s1_again"] and "as ppo_s1" in why["ppo_s1_again"]


def test_a_model_that_is_not_the_recorded_one_is_refused(tmp_path):
    """A folder whose model.zip is another run's (replaced, or a symbolic link to it) is not
    scored: its meta.json's SHA-256 of model.zip does not match, or it is not a regular
    file."""
    runs = [_untrained_run(tmp_path / f"ppo_s{s}", s) for s in (0, 1)]
    swapped = _untrained_run(tmp_path / "ppo_s2", 2)
    (tmp_path / "ppo_s2" / "model.zip").write_bytes((tmp_path / "ppo_s0" / "model.zip")
                                                    .read_bytes())
    linked = _untrained_run(tmp_path / "ppo_s3", 3)
    (tmp_path / "ppo_s3" / "model.zip").unlink()
    (tmp_path / "ppo_s3" / "model.zip").symlink_to(tmp_path / "ppo_s1" / "model.zip")
    table = lb.build([*runs, swapped, linked], str(tmp_path / "board"), TINY)
    (entry,) = table["tasks"]["PeristalticPumpRandomized-v0"]["entries"]
    assert entry["runs"] == ["ppo_s0", "ppo_s1"]
    why = {s["run"]: s["why"] for s in table["skipped"]}
    assert "SHA-256 differs" in why["ppo_s2"] and "meta.json" in why["ppo_s2"]
    assert "symbolic link" in why["ppo_s3"]


def test_a_one_seed_entry_writes_null_not_nan(tmp_path):
    """issue 29: a one-seed entry wrote NaN (its bootstrap interval) into the JSON."""
    def no_constant(name):
        raise AssertionError(f"{name} in leaderboard.json")

    out = tmp_path / "board"
    lb.build([_untrained_run(tmp_path / "ppo_s0", 0)], str(out), TINY)
    table = json.loads((out / "leaderboard.json").read_text(), parse_constant=no_constant)
    (entry,) = table["tasks"]["PeristalticPumpRandomized-v0"]["entries"]
    assert entry["n_seeds"] == 1 and entry["iqm_ci95"] == [None, None]
    (row,) = [r for r in (out / "leaderboard.md").read_text().splitlines() if "| 1 (of 2) |" in r]
    assert "**" not in row and "(one seed)" in row  # under the seeds asked: plain, no interval


def test_out_must_be_a_leaderboard_folder(tmp_path):
    """--out: a user's folder (a leaderboard.md of their own) is refused, its bytes
    unchanged; an empty name and a regular file are refused; a leaderboard's own folder,
    and one of an earlier version (no marker), are reused."""
    from solvers.io import RUN_MARKER, ForeignFolderError, OutputFolderError

    runs = [_untrained_run(tmp_path / "ppo_s0", 0)]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "leaderboard.md").write_text("my notes\n")
    with pytest.raises(ForeignFolderError, match="holds files that no micropump leaderboard"):
        lb.build(runs, str(mine), TINY)
    assert sorted(os.listdir(mine)) == ["leaderboard.md"]
    assert (mine / "leaderboard.md").read_text() == "my notes\n"
    with pytest.raises(ValueError, match="empty"):
        lb.build(runs, "", TINY)
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputFolderError, match="not a folder"):
        lb.build(runs, str(tmp_path / "file"), TINY)
    board = tmp_path / "board"
    lb.build(runs, str(board), TINY)
    assert (board / RUN_MARKER).is_file()
    md = (board / "leaderboard.md").read_text()
    lb.build(runs, str(board), TINY)  # its own folder: reused
    (board / RUN_MARKER).unlink()  # as an earlier version left it
    lb.build(runs, str(board), TINY)
    assert (board / RUN_MARKER).is_file() and (board / "leaderboard.md").read_text() == md


def test_an_rllib_run_is_identified_by_its_policy_module(tmp_path):
    """RLlib meta.json records no model hash: a run is identified by the files of its
    checkpoint's policy module, so a copy of the folder (its seed edited) is the same model."""
    import shutil

    src = os.path.join(os.path.dirname(__file__), "fixtures", "rl", "rllib-ppo_caseII_98k_s0")
    meta = lb.read_run(src)
    ident = lb.model_identity(src, meta)
    copy = _copy_run(src, tmp_path / "copy", seed=7)
    assert lb.model_identity(copy, lb.read_run(copy)) == ident
    other = tmp_path / "other"
    shutil.copytree(src, other)
    weights = other / "checkpoint" / "learner_group" / "learner" / "rl_module" / \
        "default_policy" / "module_state.pkl"
    weights.write_bytes(weights.read_bytes() + b"\0")
    assert lb.model_identity(str(other), meta) != ident
