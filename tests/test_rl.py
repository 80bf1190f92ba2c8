import json
import os
import shutil

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import micropump_env  # noqa: E402
from agents.rl import evaluate, train  # noqa: E402


@pytest.mark.slow
def test_ppo_smoke_train_save_reload(tmp_path):
    out = tmp_path / "ppo"
    meta = train("ppo", "PeristalticPump-v1", 256, str(out), n_envs=2, eval_freq=64,
                 vec_env="subproc")
    assert (out / "model.zip").exists() and (out / "vecnormalize.pkl").exists()
    assert any((out / "checkpoints").iterdir())  # checkpoints incl. normalization statistics
    assert any(p.name.endswith(".pkl") for p in (out / "checkpoints").iterdir())
    assert meta["baseline_return"] > 0
    res = evaluate(str(out), episodes=1)
    assert res["episodes"] == 1 and res["mean_return"] == res["mean_return"]
    with pytest.raises(FileExistsError):
        train("ppo", "PeristalticPump-v1", 64, str(out))
    json.dumps(res)
    from agents.report import CAPTION_WIDTH, learning_curve

    fig = learning_curve([str(out)], str(tmp_path / "curve.png"), {"paper's drive": 1.0},
                         "python x.py " + "a/run " * CAPTION_WIDTH)  # a caption of many lines
    assert open(fig, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="unknown; valid ids"):
        train("ppo", "Nope-v0", 64, str(tmp_path / "x"))
    with pytest.raises(ValueError, match="algorithm"):
        train("dqn", "PeristalticPump-v1", 64, str(tmp_path / "y"))
    with pytest.raises(ValueError, match="expected a folder"):
        evaluate(str(tmp_path))


def test_zoo_hyperparameter_files_parse(tmp_path):
    import torch.nn as nn

    from agents.hyperparams import default_file, load_hyperparams

    folder = os.path.dirname(default_file("ppo"))
    files = [os.path.join(folder, f) for f in sorted(os.listdir(folder)) if f.endswith(".yml")]
    assert default_file("ppo") in files and default_file("sac") in files
    for path in files:  # every shipped file, for both pumps
        for env_id in ("PeristalticPump-v1", "GearPump-v1"):
            hp = load_hyperparams(path, env_id)
            assert hp["n_envs"] >= 1 and hp["n_timesteps"] >= 1
            assert hp["normalize"] == {} and isinstance(hp["policy_kwargs"]["net_arch"], list)
    f = tmp_path / "hp.yml"
    f.write_text("PeristalticPump-v1:\n  n_envs: 4\n  learning_rate: lin_1e-3\n"
                 "  policy_kwargs: \"dict(net_arch=[8], activation_fn=nn.Tanh)\"\n"
                 "  normalize: \"{'norm_obs': True, 'norm_reward': False}\"\n")
    hp = load_hyperparams(str(f), "PeristalticPump-v1")
    assert hp["algo_kwargs"]["learning_rate"](0.5) == pytest.approx(5e-4)
    assert hp["policy_kwargs"]["activation_fn"] is nn.Tanh
    assert hp["normalize"] == {"norm_obs": True, "norm_reward": False}
    for text, match in (("GearPump-v1: {}\n", "no entry for PeristalticPump-v1"),
                        ("PeristalticPump-v1:\n  frame_stack: 2\n", "frame_stack: not supported"),
                        ("PeristalticPump-v1:\n  policy_kwargs: \"__import__('os')\"\n",
                         "is not a literal"),
                        ("PeristalticPump-v1:\n  n_envs: 0\n", "must be a positive integer"),
                        ("PeristalticPump-v1: [\n", "not YAML")):
        f.write_text(text)
        with pytest.raises(ValueError, match=match):
            load_hyperparams(str(f), "PeristalticPump-v1")


@pytest.mark.slow
def test_resume_continues_steps_normalization_and_replay_buffer(tmp_path):
    import pickle

    from agents.rl import ResumeWarning, latest_save, resume

    out = tmp_path / "ppo"
    kw = {"case": "II", "P": 376.6}
    train("ppo", "PeristalticPump-v1", 128, str(out), n_envs=2, eval_freq=32, env_kwargs=kw)
    # a run killed before its end keeps its meta.json and checkpoints: it resumes from them
    killed = tmp_path / "killed"
    shutil.copytree(out, killed)
    for name in ("model.zip", "vecnormalize.pkl"):
        (killed / name).unlink()
    meta = json.loads((killed / "meta.json").read_text())
    meta.pop("steps_done")
    (killed / "meta.json").write_text(json.dumps(meta))
    assert latest_save(str(killed), meta)["steps"] == 128  # the last checkpoint
    assert resume(str(killed), steps=192)["resumed_from"] == [128]
    # the evaluation log goes on where it was (2 envs, an evaluation every 32 calls; PPO
    # completes its 128-step rollout, so the run ends at 256)
    assert np.load(killed / "eval" / "evaluations.npz")["timesteps"].tolist() == [64, 128, 192,
                                                                                   256]
    with open(out / "vecnormalize.pkl", "rb") as f:
        count0 = pickle.load(f).obs_rms.count
    with pytest.raises(ValueError, match="already at 128 of 128 steps"):
        resume(str(out))
    meta = resume(str(out), steps=256)
    assert meta["steps_done"] == 256 and meta["resumed_from"] == [128]
    assert np.load(out / "eval" / "evaluations.npz")["timesteps"].tolist() == [64, 128, 192,
                                                                                256]
    with open(out / "vecnormalize.pkl", "rb") as f:
        assert pickle.load(f).obs_rms.count > count0 + 100  # statistics reloaded, not reset
    assert latest_save(str(out), meta)["steps"] == 256
    sac = tmp_path / "sac"
    train("sac", "PeristalticPump-v1", 64, str(sac), n_envs=2, eval_freq=16, env_kwargs=kw)
    meta = resume(str(sac), steps=96)
    from stable_baselines3 import SAC

    model = SAC.load(sac / "model.zip")
    model.load_replay_buffer(sac / "replay_buffer.pkl")
    assert meta["steps_done"] == 96 and model.replay_buffer.size() == 96 // 2
    # a folder without its buffer (as one is shipped) resumes with a warning that says so
    bare = tmp_path / "sac_bare"
    shutil.copytree(sac, bare, ignore=shutil.ignore_patterns("*replay_buffer*"))
    with pytest.warns(ResumeWarning, match="no replay buffer"):
        assert resume(str(bare), steps=112)["steps_done"] == 112


def test_train_cli_takes_case_env_kwargs_and_hyperparams(tmp_path, capsys):
    from micropump_env.cli import main

    hp = tmp_path / "hp.yml"
    hp.write_text("PeristalticPump-v1:\n  n_envs: 2\n  n_timesteps: 64\n  n_steps: 32\n"
                  "  batch_size: 32\n  policy_kwargs: \"dict(net_arch=[16])\"\n")
    out = tmp_path / "run"
    assert main(["train", "ppo", "--case", "V", "--env-kwargs", '{"P": 4.17e5}',
                 "--hyperparams", str(hp), "--out", str(out), "--json"]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["env_kwargs"] == {"P": 4.17e5, "preset": "reduced", "case": "V"}
    assert meta["steps_done"] == 64 and meta["n_envs"] == 2
    assert meta["hyperparams"]["policy_kwargs"] == {"net_arch": [16]}
    assert main(["train", "ppo", "--hyperparams", str(tmp_path / "none.yml"),
                 "--out", str(tmp_path / "x")]) == 2


def test_rl_zoo3_trains_on_the_environments(tmp_path):
    # python -m rl_zoo3.train ... --gym-packages micropump_env -conf FILE, with the project's
    # PPO file made small (2 envs, one 64-step update) and P given (no calibration wait)
    pytest.importorskip("rl_zoo3")
    import os
    import subprocess
    import sys

    import yaml

    from agents.hyperparams import default_file

    with open(default_file("ppo")) as f:
        conf = yaml.safe_load(f)
    entry = {**conf["PeristalticPump-v1"], "n_envs": 2, "n_steps": 32, "batch_size": 32,
             "env_kwargs": {"P": 376.6}}
    (tmp_path / "ppo.yml").write_text(yaml.safe_dump({"PeristalticPump-v1": entry}))
    env = {**os.environ, "MICROPUMP_CACHE": str(tmp_path / "cache"),
           "MPLCONFIGDIR": str(tmp_path / "mpl")}
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env",
           "PeristalticPump-v1", "--gym-packages", "micropump_env", "-conf", "ppo.yml",
           "-f", "logs", "-n", "64", "--eval-freq", "-1", "--seed", "0"]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    run = tmp_path / "logs" / "ppo" / "PeristalticPump-v1_1"
    assert (run / "PeristalticPump-v1.zip").exists()
    assert (run / "PeristalticPump-v1" / "vecnormalize.pkl").exists()


def test_shipped_model_loads_and_beats_the_paper_drive(capsys):
    # results/rl/ppo_caseII_65k_s0 (docs/rl.md; its model, statistics and meta.json copied
    # into tests/fixtures): the measured 1.19x on 3 seeded episodes
    from pathlib import Path

    from micropump_env.cli import main

    model = Path(__file__).resolve().parent / "fixtures" / "rl" / "ppo_caseII_65k_s0"
    # trained on the v0 id (its meta.json): played on it, which warns that it is deprecated
    with pytest.warns(micropump_env.DeprecatedTaskWarning, match="PeristalticPump-v0 is dep"):
        assert main(["evaluate", str(model), "--episodes", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["training_steps"] == 65536 and res["over_baseline"] > 1.15


def test_shipped_ppo_model_reaches_the_open_loop_optimum(capsys):
    # results/rl/ppo-gsde-std-2_caseII_65k_s0 (docs/rl.md; copied into tests/fixtures): SB3
    # PPO with gSDE (log_std_init -2) from scratch, measured
    # 2.11x the paper's drive on 3 episodes (the CMA-ES drive: 2.04x)
    from pathlib import Path

    from micropump_env.cli import main

    model = Path(__file__).resolve().parent / "fixtures" / "rl" / "ppo-gsde-std-2_caseII_65k_s0"
    with pytest.warns(micropump_env.DeprecatedTaskWarning, match="PeristalticPump-v0 is dep"):
        assert main(["evaluate", str(model), "--episodes", "3", "--json"]) == 0  # a v0 run
    res = json.loads(capsys.readouterr().out)
    assert res["training_steps"] == 65536 and res["over_baseline"] >= 1.8
