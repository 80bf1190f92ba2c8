import json

import pytest

pytest.importorskip("stable_baselines3")

from agents.rl import evaluate, train  # noqa: E402


def test_ppo_smoke_train_save_reload(tmp_path):
    out = tmp_path / "ppo"
    meta = train("ppo", "PeristalticPump-v0", 256, str(out), n_envs=2, eval_freq=64,
                 vec_env="subproc")
    assert (out / "model.zip").exists() and (out / "vecnormalize.pkl").exists()
    assert any((out / "checkpoints").iterdir())  # checkpoints incl. normalization statistics
    assert any(p.name.endswith(".pkl") for p in (out / "checkpoints").iterdir())
    assert meta["baseline_return"] > 0
    res = evaluate(str(out), episodes=1)
    assert res["episodes"] == 1 and res["mean_return"] == res["mean_return"]
    with pytest.raises(FileExistsError):
        train("ppo", "PeristalticPump-v0", 64, str(out))
    json.dumps(res)


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="unknown; valid ids"):
        train("ppo", "Nope-v0", 64, str(tmp_path / "x"))
    with pytest.raises(ValueError, match="algorithm"):
        train("dqn", "PeristalticPump-v0", 64, str(tmp_path / "y"))
    with pytest.raises(ValueError, match="expected a folder"):
        evaluate(str(tmp_path))
