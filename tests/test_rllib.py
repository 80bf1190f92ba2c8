"""Ray RLlib backend: train on a local Ray instance with a remote env runner stepping the
batched env, resume (the step counter and the checkpoint continue), evaluate."""

import json
import shutil
import subprocess
import sys
import tempfile

import pytest

pytest.importorskip("ray.rllib")
pytest.importorskip("stable_baselines3")

import micropump_env  # noqa: E402


@pytest.fixture
def local_ray(tmp_path, monkeypatch):
    """A local Ray instance whose session files and token stay in temporary folders (a short
    path: Ray's unix sockets allow ~107 characters)."""
    import ray

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    ray.init(include_dashboard=False, log_to_driver=False, num_cpus=2, _temp_dir=temp)
    try:
        yield temp
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.slow
def test_rllib_trains_resumes_and_evaluates(tmp_path, local_ray):
    from agents.rllib import (
        RECORD_KEY,
        checkpoint_files,
        evaluate_rllib,
        latest_checkpoint,
        read_meta,
        resume_rllib,
        train_rllib,
    )

    out = tmp_path / "rllib"
    meta = train_rllib("PeristalticPump-v1", 64, str(out), n_envs=2, num_env_runners=1,
                       hyperparams={"algo_kwargs": {"n_steps": 32, "batch_size": 32,
                                                    "n_epochs": 1}},
                       progress=False)
    assert meta["steps_done"] >= 64 and meta["backend"] == "rllib"
    assert latest_checkpoint(str(out)) is not None
    # every save is recorded: the SHA-256 of each checkpoint file, in meta.json
    assert read_meta(str(out))[RECORD_KEY] == checkpoint_files(latest_checkpoint(str(out)))
    first = meta["steps_done"]
    with pytest.raises(ValueError, match="already at"):
        resume_rllib(str(out), progress=False)
    meta = resume_rllib(str(out), steps=first + 64, progress=False)
    assert meta["steps_done"] >= first + 64 and meta["resumed_from"] == [first]
    lines = [json.loads(s) for s in (out / "progress.jsonl").read_text().splitlines()]
    steps = [ln["env_steps"] for ln in lines]
    assert steps == sorted(steps) and steps[0] == first and steps[-1] == meta["steps_done"]
    assert read_meta(str(out))[RECORD_KEY] == checkpoint_files(latest_checkpoint(str(out)))
    res = evaluate_rllib(str(out), episodes=1)
    assert res["backend"] == "rllib" and res["baseline_return"] > 0
    assert res["mean_return"] == res["mean_return"]  # finite
    json.dumps(res)


def test_rllib_cli_options_and_errors(tmp_path):
    run = [sys.executable, "-m", "micropump_env.cli"]
    h = subprocess.run(run + ["train", "ppo", "--help"], capture_output=True, text=True,
                       check=True)
    assert "--library" in h.stdout and "--address" in h.stdout and "--env-runners" in h.stdout
    r = subprocess.run(run + ["train", "sac", "--library", "rllib", "--out",
                              str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode != 0 and "trains ppo only" in r.stderr
    r = subprocess.run(run + ["train", "ppo", "--address", "auto", "--out",
                              str(tmp_path / "y")], capture_output=True, text=True)
    assert r.returncode != 0 and "with --library rllib only" in r.stderr
    from agents.rllib import ppo_config, train_rllib

    for kw, match in (({"steps": -5}, "steps=-5"), ({"n_envs": 0}, "n_envs=0"),
                      ({"num_env_runners": -1}, "num_env_runners=-1")):
        args = {"steps": 64, "n_envs": 2, **kw}
        with pytest.raises(ValueError, match=match):
            train_rllib("PeristalticPump-v1", args.pop("steps"), str(tmp_path / "z"),
                        args.pop("n_envs"), **args)

    with pytest.raises(ValueError, match="not mapped onto RLlib"):
        ppo_config("PeristalticPump-v1", {}, 2, 0, hyperparams={"algo_kwargs": {"vf_coef": 1}})


def test_shipped_rllib_model_reaches_the_cmaes_level(capsys):
    # results/rl/rllib-ppo_caseII_98k_s0 (docs/rl.md; its checkpoint and meta.json copied into
    # tests/fixtures): measured 2.10x the paper's drive on 3 episodes
    from pathlib import Path

    from micropump_env.cli import main

    model = Path(__file__).resolve().parent / "fixtures" / "rl" / "rllib-ppo_caseII_98k_s0"
    # trained on the v0 id (its meta.json): played on it, which warns that it is deprecated
    with pytest.warns(micropump_env.DeprecatedTaskWarning, match="PeristalticPump-v0 is dep"):
        assert main(["evaluate", str(model), "--episodes", "3", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["backend"] == "rllib" and res["training_steps"] == 98304
    assert res["over_baseline"] >= 1.8
