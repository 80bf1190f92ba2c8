"""`micropump train apg`: the console command of agents.apg (its own options), a tiny run
that writes a loadable policy, and a refused option as a one-line error."""

import json
import shutil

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


# 32 fluid steps a period (a third of case V's 96 at the reduced preset) and the drive
# amplitude given (um^4/s^2: no calibration wait), as tests/test_apg.py trains
TINY_RUN = ["--case", "V", "--num-envs", "1", "--episode-steps", "4", "--horizon", "2",
            "--n-eval", "1", "--env-kwargs", '{"steps_per_period": 32, "P": 4.0e5}']


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished tiny run (8 steps, case V), trained once for the module."""
    out = tmp_path_factory.mktemp("apg") / "apg"
    assert main(["train", "apg", *TINY_RUN, "--steps", "8", "--out", str(out), "--json"]) == 0
    return out


@pytest.fixture
def trained(finished_run, tmp_path):
    """A copy of the finished tiny run, for a test to change."""
    out = tmp_path / "apg"
    shutil.copytree(finished_run, out)
    return out


def _files(out):
    return {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}


def test_resume_without_checkpoint_is_refused_and_keeps_the_policy(trained, capsys):
    (trained / "checkpoint.pt").unlink()
    before = _files(trained)
    assert main(["train", "apg", "--resume", "--steps", "16", "--out", str(trained)]) == 2
    err = capsys.readouterr().err
    assert "no checkpoint.pt" in err and "--resume" in err and len(err.strip().splitlines()) == 1
    assert _files(trained) == before  # the trained policy.pt is not overwritten


def test_resume_of_a_damaged_checkpoint_is_one_line(trained, capsys):
    good = (trained / "checkpoint.pt").read_bytes()
    for damaged in (good[:len(good) // 3], b"garbage" * 50):
        (trained / "checkpoint.pt").write_bytes(damaged)
        before = _files(trained)
        assert main(["train", "apg", "--resume", "--steps", "16", "--out", str(trained)]) == 2
        err = capsys.readouterr().err
        assert "damaged or not a torch file" in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
        assert _files(trained) == before


def test_resume_with_other_options_is_refused_by_name(trained, capsys):
    before = _files(trained)
    argv = ["train", "apg", "--resume", "--steps", "16", "--out", str(trained)]
    assert main(argv + ["--case", "V", "--lr", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "--lr 0.5 and --resume: the run in" in err and "has 0.003" in err
    assert "--case" not in err
    assert main(argv + ["--case", "II", "--hidden", "8"]) == 2
    err = capsys.readouterr().err
    # the command layer names the first option that differs (in the order of their names)
    assert "--case II and --resume: the run in" in err and "has V" in err
    assert _files(trained) == before
    with pytest.raises(ValueError, match=r"lr=0\.5 differs from the run's 0\.003"):
        from agents.apg import train_apg

        train_apg(str(trained), lr=0.5, steps=16, resume=True, progress=False)
    # options that agree with the run's (or are left at their defaults) are taken
    assert main(argv + ["--case", "V", "--num-envs", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps_done"] == 16


def test_a_run_whose_every_episode_fails_exits_2(tmp_path, capsys):
    from agents.apg import AllEpisodesFailedError, train_apg

    # a force bound 10**4 times the calibrated one: the particles leave the fluid at once
    kw = {"case": "V", "steps_per_period": 32, "P": 4.0e9}
    with pytest.raises(AllEpisodesFailedError) as e:
        train_apg(str(tmp_path / "lib"), env_kwargs=kw, num_envs=1, episode_steps=2,
                  horizon=2, steps=2, n_eval=1, progress=False)
    assert isinstance(e.value, ValueError)
    assert e.value.failures and all("ParticleError" in f for f in e.value.failures)
    assert main(["train", "apg", "--env-kwargs", json.dumps(kw), "--num-envs", "1",
                 "--episode-steps", "2", "--horizon", "2", "--steps", "2", "--n-eval", "1",
                 "--out", str(tmp_path / "cli")]) == 2
    err = capsys.readouterr().err
    assert "every training episode failed" in err and "ParticleError" in err


def test_an_mlp_past_the_memory_limit_is_refused_before_allocation(tmp_path, capsys):
    from agents.apg import MAX_POLICY_BYTES, policy_bytes

    assert policy_bytes(39, 6, [64, 64]) == 4 * 8 * (39 * 64 + 64 + 64 * 64 + 64 + 64 * 6 + 6)
    assert policy_bytes(1, 1, [100000, 100000]) > MAX_POLICY_BYTES
    out = tmp_path / "huge"
    assert main(["train", "apg", "--hidden", "100000", "100000", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "hidden" in err and "10,000,400,001 parameters" in err and "GiB" in err
    assert not out.exists()
