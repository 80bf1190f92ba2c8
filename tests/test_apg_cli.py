"""`micropump train apg`: the console command of agents.apg (its own options), a tiny run
that writes a loadable policy, and a refused option as a one-line error."""

import json

import pytest

pytest.importorskip("torch")

from micropump_env.cli import main  # noqa: E402


def test_train_apg_command_writes_a_loadable_policy(tmp_path, capsys):
    out = tmp_path / "apg"
    assert main(["train", "apg", "--case", "V", "--num-envs", "1", "--episode-steps", "4",
                 "--horizon", "2", "--steps", "8", "--n-eval", "1", "--out", str(out),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps_done"] >= 8 and (out / "policy.pt").is_file()
    from agents.apg import load_apg_policy

    actor = load_apg_policy(str(out))
    import gymnasium as gym

    env = gym.make(actor.env_id, **actor.env_kwargs)
    obs, _ = env.reset(seed=0)
    assert env.action_space.contains(actor(obs))


def test_train_apg_refuses_a_bad_option(tmp_path, capsys):
    assert main(["train", "apg", "--steps", "-3", "--out", str(tmp_path / "x")]) == 2
    assert "--steps" in capsys.readouterr().err
