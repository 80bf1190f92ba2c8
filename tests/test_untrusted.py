"""Untrusted stable-baselines3 run folders (issue 29, item 3): ``micropump evaluate DIR`` and
the leaderboard's ``run_policy`` load a policy as data only (``agents.policy_files``), so a
payload put in any file of a folder does not run, and a file that is not the one the run
recorded (another run's, truncated, a link to an endless special file) is refused.

Each payload is a pickle whose ``__reduce__`` touches a marker file: the test first shows
that it is live (unpickling it creates a control marker), then that the command did not
create its marker. On the code before agents/policy_files.py (SB3's ``load``, ``pickle.load``
of vecnormalize.pkl) the payloads ran and the foreign, truncated and linked files were loaded
or hung."""

import base64
import hashlib
import io
import json
import os
import pathlib
import pickle
import shutil
import subprocess
import sys
import zipfile

import pytest

pytest.importorskip("stable_baselines3")

from agents import leaderboard as lb  # noqa: E402
from micropump_env.cli import main  # noqa: E402

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures" / "rl"
RUN = FIXTURES / "ppo_caseII_65k_s0"
OTHER = FIXTURES / "ppo-gsde-std-2_caseII_65k_s0"
# the command in a fresh interpreter, so that a hang is a timeout, not a stuck test session
CLI = "import sys; from micropump_env.cli import main; sys.exit(main(sys.argv[1:]))"
RUN_POLICY = ("import json, sys; from agents.leaderboard import run_policy\n"
              "meta = json.load(open(sys.argv[1] + '/meta.json'))\n"
              "try:\n    run_policy(sys.argv[1], meta)\n"
              "except ValueError as exc:\n    print(exc, file=sys.stderr); sys.exit(2)\n")


class Payload:
    """Unpickled, it creates the file ``marker`` (``pathlib.Path.touch``): code from the
    folder running."""

    def __init__(self, marker) -> None:
        self.marker = pathlib.Path(marker)

    def __reduce__(self):
        return (pathlib.Path.touch, (self.marker,))


def payload(tmp_path, marker) -> bytes:
    """The payload's pickle, shown live: unpickled here it touches a control marker."""
    control = tmp_path / "control-marker"
    pickle.loads(pickle.dumps(Payload(control)))
    assert control.exists()
    control.unlink()
    return pickle.dumps(Payload(marker))


def sha(path) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def record(folder, name: str) -> None:
    """Put ``name``'s current SHA-256 into meta.json ``saved.files``: what a hostile folder
    does so that the hash check passes (it controls meta.json too)."""
    meta = json.loads((folder / "meta.json").read_text())
    meta["saved"]["files"][name] = sha(folder / name)
    (folder / "meta.json").write_text(json.dumps(meta))


def rezip(folder, replace: dict) -> None:
    """Rewrite ``folder/model.zip`` with the members of ``replace`` (name -> bytes)."""
    src = (folder / "model.zip").read_bytes()
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(src)) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, replace.get(info.filename, zin.read(info)))
    (folder / "model.zip").write_bytes(out.getvalue())


def serialized_payload(folder, marker, tmp_path) -> None:
    """A ``":serialized:"`` entry of model.zip's data (what SB3's ``load`` cloudpickle-loads)
    replaced by the payload."""
    with zipfile.ZipFile(folder / "model.zip") as z:
        data = json.loads(z.read("data"))
    assert ":serialized:" in data["policy_class"]
    data["policy_class"] = {":type:": "<class 'abc.ABCMeta'>", ":serialized:":
                            base64.b64encode(payload(tmp_path, marker)).decode()}
    rezip(folder, {"data": json.dumps(data).encode()})


def weights_payload(folder, marker, tmp_path) -> None:
    """policy.pth replaced by a torch file that holds the payload instead of tensors."""
    import torch

    def pth(target) -> bytes:
        buf = io.BytesIO()
        torch.save({"mlp_extractor.policy_net.0.weight": Payload(target)}, buf)
        return buf.getvalue()

    control = tmp_path / "control-marker"  # live: a full (not weights-only) load runs it
    torch.load(io.BytesIO(pth(control)), weights_only=False)
    assert control.exists()
    control.unlink()
    rezip(folder, {"policy.pth": pth(marker)})


@pytest.fixture
def run(tmp_path):
    """A copy of the shipped run ``RUN`` as a run of the current id: trained on
    PeristalticPump-v0, which makes the same environment as -v1 (these tests are of hostile
    files, not of the deprecated id, whose warning would be a second line on stderr)."""
    out = tmp_path / "run"
    shutil.copytree(RUN, out)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["env_id"] == "PeristalticPump-v0"
    (out / "meta.json").write_text(json.dumps({**meta, "env_id": "PeristalticPump-v1"}))
    return out


def err_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def evaluate_cli(folder) -> int:
    return main(["evaluate", str(folder), "--episodes", "1", "--json"])


def run_policy(folder):
    return lb.run_policy(str(folder), json.loads((folder / "meta.json").read_text()))


# -- (a) vecnormalize.pkl -------------------------------------------------------------------
def test_payload_as_vecnormalize_pkl_does_not_run_in_evaluate(run, tmp_path, capsys):
    marker = tmp_path / "marker"
    (run / "vecnormalize.pkl").write_bytes(payload(tmp_path, marker))
    record(run, "vecnormalize.pkl")
    # the pickle is not read at all: the statistics come from vecnormalize.json
    assert evaluate_cli(run) == 0
    assert not marker.exists()
    assert json.loads(capsys.readouterr().out)["episodes"] == 1


def test_payload_as_vecnormalize_pkl_does_not_run_in_the_leaderboard(run, tmp_path):
    import numpy as np

    marker = tmp_path / "marker"
    (run / "vecnormalize.pkl").write_bytes(payload(tmp_path, marker))
    policy = run_policy(run)
    assert not marker.exists()
    assert policy(np.zeros((2, 39), dtype=np.float32)).shape == (2, 6)


# -- (b) a ":serialized:" entry of model.zip's data -----------------------------------------
@pytest.mark.parametrize("recorded", [False, True])
def test_serialized_payload_in_model_zip_does_not_run_in_evaluate(run, tmp_path, capsys,
                                                                  recorded):
    marker = tmp_path / "marker"
    serialized_payload(run, marker, tmp_path)
    if not recorded:  # the record still lists the shipped model: refused by its hash
        assert evaluate_cli(run) == 2
        err = err_line(capsys)
        assert "model.zip" in err and "another run's model" in err
    else:  # the folder's own record lists the edited archive: loaded, the entry never read
        record(run, "model.zip")
        assert evaluate_cli(run) == 0
        assert json.loads(capsys.readouterr().out)["episodes"] == 1
    assert not marker.exists()


@pytest.mark.parametrize("recorded", [False, True])
def test_serialized_payload_in_model_zip_does_not_run_in_the_leaderboard(run, tmp_path,
                                                                         recorded):
    marker = tmp_path / "marker"
    serialized_payload(run, marker, tmp_path)
    if not recorded:
        with pytest.raises(ValueError, match="model.zip.*another run's model"):
            run_policy(run)
    else:
        record(run, "model.zip")
        run_policy(run)
    assert not marker.exists()


# -- (c) policy.pth that is not weights -----------------------------------------------------
def test_payload_as_policy_pth_is_refused_by_evaluate(run, tmp_path, capsys):
    marker = tmp_path / "marker"
    weights_payload(run, marker, tmp_path)
    record(run, "model.zip")  # the hash passes: the weights-only reader refuses it
    assert evaluate_cli(run) == 2
    err = err_line(capsys)
    assert "model.zip" in err and "policy.pth is not weights only" in err
    assert not marker.exists()


def test_payload_as_policy_pth_is_refused_by_the_leaderboard(run, tmp_path):
    marker = tmp_path / "marker"
    weights_payload(run, marker, tmp_path)
    record(run, "model.zip")
    with pytest.raises(ValueError, match="policy.pth is not weights only"):
        run_policy(run)
    assert not marker.exists()


# -- files that are not the run's -----------------------------------------------------------
def test_model_of_another_run_is_refused(run, capsys):
    shutil.copy(OTHER / "model.zip", run / "model.zip")
    assert evaluate_cli(run) == 2
    err = err_line(capsys)
    assert f"{str(run / 'model.zip')!r}" in err and "another run's model" in err
    assert str(run / "meta.json") in err
    with pytest.raises(ValueError, match="another run's model"):
        run_policy(run)


def test_statistics_of_another_run_are_refused(run, capsys):
    shutil.copy(OTHER / "vecnormalize.json", run / "vecnormalize.json")
    assert evaluate_cli(run) == 2
    err = err_line(capsys)
    assert "vecnormalize.json" in err and "another run's model" in err


@pytest.mark.parametrize("recorded", [False, True])
def test_truncated_model_zip_is_refused(run, capsys, recorded):
    data = (run / "model.zip").read_bytes()
    (run / "model.zip").write_bytes(data[:len(data) // 2])
    if recorded:
        record(run, "model.zip")
    assert evaluate_cli(run) == 2
    err = err_line(capsys)
    assert "model.zip" in err
    assert ("not a readable model archive" if recorded else "another run's model") in err
    with pytest.raises(ValueError, match="model.zip"):
        run_policy(run)


@pytest.mark.parametrize("code", [CLI, RUN_POLICY], ids=["evaluate", "run_policy"])
@pytest.mark.parametrize("special", ["symlink to /dev/zero", "fifo"])
def test_model_zip_that_is_not_a_regular_file_is_refused_without_hanging(run, code, special):
    (run / "model.zip").unlink()
    if special == "fifo":
        os.mkfifo(run / "model.zip")
        why = "a FIFO, not a regular file"
    else:
        if not os.path.exists("/dev/zero"):
            pytest.skip("no /dev/zero")
        os.symlink("/dev/zero", run / "model.zip")
        why = "a symbolic link"
    argv = ["evaluate", str(run)] if code is CLI else [str(run)]
    res = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                         timeout=240, cwd=run.parent)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert "Traceback" not in res.stderr and len(lines) == 1, res.stderr[-2000:]
    assert "model.zip" in lines[0] and why in lines[0]


def test_meta_json_that_is_a_link_to_dev_zero_is_refused(run, capsys):
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    (run / "meta.json").unlink()
    os.symlink("/dev/zero", run / "meta.json")
    assert evaluate_cli(run) == 2
    err = err_line(capsys)
    assert "meta.json" in err and "a symbolic link" in err


def test_folder_without_statistics_as_data_is_refused(run, capsys):
    (run / "vecnormalize.json").unlink()  # a folder from before: only the pickle
    assert evaluate_cli(run) == 2
    err = err_line(capsys)
    assert "no vecnormalize.json" in err and "vecnormalize.pkl is a pickle" in err
    assert "convert_statistics.py" in err


# -- what training records -------------------------------------------------------------------
def test_training_writes_statistics_as_data_with_their_hashes(tiny_ppo_run, tmp_path, capsys):
    """Beside every vecnormalize.pkl (final, checkpoints) a vecnormalize.json, its SHA-256 in
    the save's record; best/ gets its statistics and record too, and each save evaluates.
    The training: conftest.py's tiny_ppo_run (64 steps, a save and an evaluation every 32)."""
    out = tmp_path / "ppo"
    shutil.copytree(tiny_ppo_run, out)  # the shared folder: its best/ record is removed below
    meta = json.loads((out / "meta.json").read_text())
    assert meta["saved"]["files"]["vecnormalize.json"] == sha(out / "vecnormalize.json")
    stats = json.loads((out / "vecnormalize.json").read_text())
    with open(out / "vecnormalize.pkl", "rb") as f:
        pkl = pickle.load(f)  # our own file, just written
    assert stats["obs_mean"] == pkl.obs_rms.mean.tolist()
    assert stats["obs_var"] == pkl.obs_rms.var.tolist()
    ck = sorted((out / "checkpoints").glob("ppo_*_steps.zip"))
    assert ck
    for z in ck:
        n = z.name[len("ppo_"):-len("_steps.zip")]
        rec = json.loads(z.with_suffix(".json").read_text())
        data = out / "checkpoints" / f"ppo_vecnormalize_{n}_steps.json"
        assert rec["files"][data.name] == sha(data) and rec["files"][z.name] == sha(z)
    best = out / "best" / "best_model.zip"
    rec = json.loads((out / "best" / "best_model.json").read_text())
    assert rec["files"] == {"best_model.zip": sha(best),
                            "vecnormalize.json": sha(out / "best" / "vecnormalize.json")}
    for target in (out, ck[-1], best):
        assert main(["evaluate", str(target), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["model"].endswith(".zip")
    # a best model without its record (a run from before records) is refused, not guessed
    (out / "best" / "best_model.json").unlink()
    assert main(["evaluate", str(best)]) == 2
    assert "no save record" in err_line(capsys)


def test_data_loader_matches_stable_baselines3(run):
    """The policy and normalization loaded as data act as SB3's own (pickle) loading of the
    same, trusted, files: the same actions bit for bit."""
    import numpy as np
    from stable_baselines3 import PPO

    meta = json.loads((run / "meta.json").read_text())
    policy = lb.run_policy(str(run), meta)
    model = PPO.load(run / "model.zip", device="cpu")
    with open(run / "vecnormalize.pkl", "rb") as f:
        stats = pickle.load(f)
    obs = np.random.default_rng(0).normal(size=(16, 39)).astype(np.float32)
    a, _ = model.predict(stats.normalize_obs(obs), deterministic=True)
    assert np.array_equal(policy(obs), np.clip(a, -1.0, 1.0))


def test_run_policy_imports_no_module_named_by_meta_json(run, tmp_path, monkeypatch):
    """gym.make imports the module of a "module:Env-v0" id: run_policy builds its env only
    for a registered micropump id (a guard for the env it makes to learn the spaces)."""
    marker = tmp_path / "marker"
    (tmp_path / "mp_hostile_module.py").write_text(
        f"import pathlib\npathlib.Path({str(marker)!r}).touch()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    meta = json.loads((run / "meta.json").read_text())
    meta["env_id"] = "mp_hostile_module:PeristalticPump-v1"
    with pytest.raises(ValueError, match="unknown; valid ids"):
        lb.run_policy(str(run), meta)
    assert not marker.exists()


@pytest.mark.parametrize("case", ["not JSON", "another environment"])
def test_statistics_as_data_that_do_not_fit_are_refused(run, capsys, case):
    """vecnormalize.json recorded by the folder's own meta.json but not statistics of this
    environment: refused naming the file (what the vecnormalize.pkl cases of
    test_cli_errors.py checked when the pickle was loaded)."""
    if case == "not JSON":
        (run / "vecnormalize.json").write_text("not json at all")
        match = "unreadable (JSONDecodeError"
    else:
        import gymnasium as gym
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        from agents.policy_files import write_statistics

        write_statistics(VecNormalize(DummyVecEnv([lambda: gym.make("CartPole-v1")])),
                         str(run / "vecnormalize.json"))
        match = "observations of shape (4,), but the environment's are (39,)"
    record(run, "vecnormalize.json")
    assert evaluate_cli(run) == 2
    err = err_line(capsys)
    assert "vecnormalize.json" in err and match in err
    with pytest.raises(ValueError, match="vecnormalize.json"):
        run_policy(run)


@pytest.mark.parametrize("kwargs, match", [
    ({"net_arch": [60000, 60000]}, "needs 3602340000 weights, but policy.pth holds"),
    ({"net_arch": [64, 64], "features_extractor_class": "os.system"},
     "policy_kwargs features_extractor_class='os.system': not loaded as data"),
    ({"net_arch": [64, 64], "n_critics": 10**6}, "n_critics=1000000: not loaded as data"),
])
def test_policy_kwargs_of_model_zip_are_data_within_bounds(run, capsys, kwargs, match):
    """model.zip's JSON policy_kwargs build the policy: a key outside the JSON ones loaded,
    or a network that policy.pth cannot fill (built, it would take gigabytes), is refused
    before anything is built."""
    with zipfile.ZipFile(run / "model.zip") as z:
        data = json.loads(z.read("data"))
    data["policy_kwargs"] = kwargs
    rezip(run, {"data": json.dumps(data).encode()})
    record(run, "model.zip")
    assert evaluate_cli(run) == 2
    err = err_line(capsys)
    assert "model.zip" in err and match in err
