"""The hostile probes of docs/reliability.md ("Run folders, saves and studies"): results that
looked right and were not, files that were lost, tracebacks where one line was due. Each test
names its probe; each failed before the fix it guards."""

import errno
import json
import os
import pickle
import shutil
import subprocess
import sys
import time

import pytest
from test_cli_errors import one_line_err

from micropump_env.cli import main

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# a trained SB3 folder (a copy of results/rl/ppo-gsde-std-2_caseII_65k_s0's model, statistics
# and meta.json)
TRAINED = os.path.join(REPO, "tests", "fixtures", "rl", "ppo-gsde-std-2_caseII_65k_s0")


def cli_env() -> dict:
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("PYTHONWARNINGS", None)
    return env


def wait_for(pred, proc, timeout: float = 240.0, poll: float = 0.2) -> None:
    """Poll ``pred`` every ``poll`` seconds until it holds (failing if ``proc`` ends first or
    after ``timeout`` seconds)."""
    t0 = time.monotonic()
    while not pred():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended first: {proc.communicate()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out")
        time.sleep(poll)


def tree(folder) -> dict:
    """{relative path: bytes} of every file below ``folder``."""
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = fh.read()
    return out


# -- silent wrong results -------------------------------------------------------------------
@pytest.fixture(scope="module")
def killed_run(tmp_path_factory, tiny_env_kwargs):
    """Probe 1: `train ppo --steps 512 --n-envs 1 --out D` (on conftest.py's tiny pump)
    killed (SIGKILL) after its 256-step checkpoint."""
    pytest.importorskip("stable_baselines3")
    d = tmp_path_factory.mktemp("killed") / "D"
    proc = subprocess.Popen(
        [sys.executable, "-m", "micropump_env.cli", "train", "ppo", "--steps", "512",
         "--n-envs", "1", "--case", "II", "--vec-env", "dummy", "--env-kwargs",
         json.dumps(tiny_env_kwargs), "--out",
         str(d), "--json"], env=cli_env(), stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL)
    # the next checkpoint (384 steps: an evaluation and 128 steps later) came 0.9 s after it
    wait_for(lambda: (d / "checkpoints" / "ppo_256_steps.json").exists(), proc, poll=0.01)
    proc.kill()
    proc.wait()
    assert not (d / "checkpoints" / "ppo_384_steps.zip").exists(), "killed too late"
    return d


def test_probe_fresh_train_into_a_killed_runs_folder_is_refused(killed_run, tmp_path, capsys):
    d = tmp_path / "D"
    shutil.copytree(killed_run, d)
    before = tree(d)
    assert main(["train", "ppo", "--steps", "128", "--n-envs", "1", "--case", "V",
                 "--out", str(d)]) == 2
    err = one_line_err(capsys)
    assert f"{str(d)!r} already holds a training (" in err and "checkpoints" in err
    assert "--resume" in err
    assert tree(d) == before  # not a byte changed


def test_probe_resume_takes_the_killed_run_not_another(killed_run, tmp_path):
    import warnings

    from agents.rl import ResumeWarning, resume, train

    d = tmp_path / "D"
    shutil.copytree(killed_run, d)
    meta = json.loads((d / "meta.json").read_text())
    assert meta["steps_done"] == 0 and meta["env_kwargs"]["case"] == "II"
    # a kill in the middle of writing the 256-step checkpoint: its model archive cut short
    ck = d / "checkpoints"
    data = (ck / "ppo_256_steps.zip").read_bytes()
    (ck / "ppo_256_steps.zip").write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = resume(str(d), steps=384)
    skipped = [str(w.message) for w in caught if issubclass(w.category, ResumeWarning)]
    assert len(skipped) == 1 and "checkpoints/ppo_256_steps.zip skipped" in skipped[0]
    assert out["resumed_from"] == [128]  # the newest intact save
    assert out["steps_done"] >= 384 and out["env_kwargs"]["case"] == "II"
    # a checkpoint of another training copied into the folder: refused, naming it
    other = tmp_path / "other"
    train("ppo", "PeristalticPump-v1", 64, str(other), n_envs=1, vec_env="dummy",
          env_kwargs={"case": "V", "P": 4.17e5, "N": 2}, eval_freq=64)
    stray = [p for p in os.listdir(other / "checkpoints") if "64_steps" in p]
    assert len(stray) == 4  # model, statistics (pickle and data), record
    for name in stray:
        shutil.copy(other / "checkpoints" / name, ck / name.replace("64", "9999"))
    rec = json.loads((ck / "ppo_9999_steps.json").read_text())
    rec["steps"] = 9999
    (ck / "ppo_9999_steps.json").write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="belongs to another training"):
        resume(str(d), steps=10240)


def test_probe_saves_are_atomic_and_recorded(killed_run):
    from agents.rl import save_record_path
    from solvers.io import TMP_PREFIX, sha256_file

    ck = killed_run / "checkpoints"
    for zip_name in ("ppo_128_steps.zip", "ppo_256_steps.zip"):
        rec = json.loads(open(save_record_path(str(ck / zip_name))).read())
        assert rec["run_id"] == json.loads((killed_run / "meta.json").read_text())["run_id"]
        for name, digest in rec["files"].items():
            assert sha256_file(str(ck / name)) == digest
    assert not [n for _, _, fs in os.walk(killed_run) for n in fs if n.startswith(TMP_PREFIX)
                and "evaluations" not in n]


def test_replace_atomic_keeps_the_old_file_when_a_write_is_cut(tmp_path):
    from solvers.io import replace_atomic

    target = tmp_path / "model.zip"
    target.write_bytes(b"the old model")

    def cut(tmp):
        with open(tmp, "wb") as f:
            f.write(b"half")
        raise KeyboardInterrupt  # a stop in the middle of the save

    with pytest.raises(KeyboardInterrupt):
        replace_atomic(str(target), cut, suffix=".zip")
    assert target.read_bytes() == b"the old model"
    assert os.listdir(tmp_path) == ["model.zip"]


@pytest.mark.parametrize("argv,message", [
    (["optimize", "cmaes", "--env-kwargs", '{"preset": "foo"}'], "preset 'foo': unknown"),
    (["optimize", "cmaes", "--env-kwargs", '{"preset": "paper"}', "--preset", "reduced"],
     "--preset 'reduced' and --env-kwargs {'preset': 'paper'}: preset given twice"),
    (["train", "ppo", "--env-kwargs", '{"preset": "foo"}'], "preset 'foo': unknown"),
    (["train", "ppo", "--env-kwargs", '{"preset": "reduced"}', "--preset", "paper"],
     "preset given twice with different values"),
    (["train", "ppo", "--env-kwargs", '{"case": "II"}', "--case", "V"],
     "--case 'V' and --env-kwargs {'case': 'II'}: case given twice"),
])
def test_probe_a_value_given_twice_is_an_error(argv, message, tmp_path, capsys):
    out = tmp_path / "o"
    assert main([*argv, "--out", str(out)]) == 2
    assert message in one_line_err(capsys)
    assert not out.exists()


def test_a_value_given_twice_and_equal_or_once_is_honoured():
    from agents.evaluators import one_value

    assert one_value({"preset": "paper"}, "preset", None, "reduced", "--preset") == "paper"
    assert one_value({"preset": "paper"}, "preset", "paper", "reduced", "--preset") == "paper"
    assert one_value({}, "preset", "paper", "reduced", "--preset") == "paper"
    assert one_value({}, "preset", None, "reduced", "--preset") == "reduced"


def test_probe_train_takes_the_preset_of_env_kwargs(tmp_path, capsys, tiny_env_kwargs):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "t"
    # --preset reduced given twice, equal: honoured (the paper preset is honoured the same
    # way, test_a_value_given_twice_and_equal_or_once_is_honoured; it is too slow to train)
    kw = {**tiny_env_kwargs, "preset": "reduced"}  # N, steps_per_period: the tiny pump's
    assert main(["train", "ppo", "--steps", "64", "--n-envs", "1", "--vec-env", "dummy",
                 "--env-kwargs", json.dumps(kw), "--preset", "reduced", "--out", str(out),
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["env_kwargs"]["preset"] == "reduced"


def test_probe_thermal_flux_one_period_refused(capsys):
    assert main(["thermal", "flux", "--periods", "1", "--json"]) == 2
    assert "--periods 1: must be an integer >= 2" in one_line_err(capsys)


def test_probe_thermal_flux_json_has_no_nan(tmp_path, capsys):
    out = tmp_path / "f.json"
    assert main(["thermal", "flux", "--peclet", "inf", "--seeds", "1", "--periods", "2",
                 "--json", "--out", str(out)]) == 0

    def no_nan(v):
        raise AssertionError(f"{v} in the JSON")

    res = json.loads(capsys.readouterr().out, parse_constant=no_nan)
    assert res["rows"][0]["n"] == 1 and res["rows"][0]["ci"] is None
    json.loads(out.read_text(), parse_constant=no_nan)


def test_probe_thermal_flux_failed_samples_exit_nonzero(tmp_path, capsys):
    # the probe was Pe 30 at 192 steps a period, which the fluid's sub-steps now
    # carry through (tests/test_substeps.py); at Pe 0.3 the thermal velocity passes even 64
    # sub-steps, a real failure: the study says so
    out = tmp_path / "f.json"
    rc = main(["thermal", "flux", "--peclet", "0.3", "--seeds", "2", "--periods", "2",
               "--json", "--out", str(out)])
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert rc == 2 and res["rows"][0]["failed"] == 2 and res["rows"][0]["mean"] is None
    err = cap.err.strip().splitlines()[-1]
    assert err.startswith("micropump: error: Pe 0.3 wave: 2 of 2 episodes failed (CFLError: ")
    assert json.loads(out.read_text())["rows"][0]["failed"] == 2


# -- lost files -----------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [["optimize", "cmaes", "--budget", "2"],
                                  ["train", "ppo", "--steps", "64", "--n-envs", "1"]])
def test_probe_a_run_into_the_users_folder_is_refused(argv, tmp_path, capsys):
    d = tmp_path / "mine"
    d.mkdir()
    files = {"log.json": b"[1]", "convergence.png": b"png", "meta.json": b"{}",
             ".tmp-draft": b"my draft"}
    for name, data in files.items():
        (d / name).write_bytes(data)
    assert main([*argv, "--out", str(d)]) == 2
    err = one_line_err(capsys)
    assert "holds files that no micropump" in err
    assert ".tmp-draft, convergence.png, log.json, meta.json" in err
    assert tree(d) == files  # nothing added, nothing removed


def test_probe_empty_out_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for argv in (["optimize", "cmaes", "--budget", "2"], ["sweep", "--grid", "W3=4"],
                 ["train", "ppo", "--steps", "64"], ["reproduce", "--no-progress"]):
        assert main([*argv, "--out", ""]) == 2
        assert "--out '': empty (give a folder name)" in one_line_err(capsys)
    assert main(["thermal", "flux", "--out", ""]) == 2
    assert "--out '': empty" in one_line_err(capsys)
    assert os.listdir(tmp_path) == []


def test_probe_thermal_flux_out_checked_before_the_work(tmp_path, capsys):
    t0 = time.perf_counter()
    assert main(["thermal", "flux", "--out", str(tmp_path)]) == 2
    assert "is a folder" in one_line_err(capsys)
    f = tmp_path / "file"
    f.write_text("")
    assert main(["thermal", "flux", "--plot", str(f / "q.png")]) == 2
    assert "is not a folder" in one_line_err(capsys)
    assert time.perf_counter() - t0 < 5  # refused, not computed (a study takes minutes)


def test_probe_disk_full_names_the_path(tmp_path):
    from solvers.io import replace_atomic

    def full(tmp):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a write() on a full disk

    with pytest.raises(OSError) as info:
        replace_atomic(str(tmp_path / "best.json"), full)
    assert info.value.filename == str(tmp_path / "best.json")
    assert info.value.errno == errno.ENOSPC
    from micropump_env.cli.contract import os_error

    assert os_error(info.value) == f"{tmp_path / 'best.json'}: No space left on device"


# -- tracebacks where one line is due -------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ["optimize", "cmaes", "--budget", "2", "--seed", "-1"],
    ["train", "ppo", "--steps", "64", "--seed", "-1"],
    ["thermal", "flux", "--seed", "-1"],
])
def test_probe_negative_seed(argv, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    assert "--seed -1: must be an integer from 0 to 4294967295" in one_line_err(capsys)


def test_probe_negative_seed_evaluate(tmp_path, capsys):
    assert main(["evaluate", TRAINED, "--seed", "-1"]) == 2
    assert "--seed -1: must be an integer from 0 to 4294967295" in one_line_err(capsys)


def test_probe_pump_amplitude_out_of_the_channel(capsys):
    assert main(["pump", "peristaltic", "--A", "1e3"]) == 2
    assert "--A 1000: the target amplitude must be at most W2/2 - a = 1.5 um" in one_line_err(
        capsys)


def test_calibration_without_a_stable_drive_is_a_value_error():
    from micropump_env.pumps import CalibrationError, PeristalticConfig, PeristalticPump
    from micropump_env.pumps.calibration import calibrate_P

    # four fluid steps a period: each drive tried breaks the CFL limit, even sub-stepped
    cfg = PeristalticConfig(case="II", steps_per_period=4, P=1.0)
    with pytest.raises(CalibrationError, match="no drive amplitude P ran stably"):
        calibrate_P(cfg, PeristalticPump, iterations=0)
    assert issubclass(CalibrationError, ValueError)


def test_probe_env_kwargs_unknown_name_train(tmp_path, capsys):
    assert main(["train", "ppo", "--env-kwargs", '{"foo": 1}', "--out",
                 str(tmp_path / "o")]) == 2
    err = one_line_err(capsys)
    assert "--env-kwargs: 'foo': not a parameter of PeristalticPump-v1; valid names: A," in err
    assert not (tmp_path / "o").exists()


# TRAINED is a shipped run of the v0 id, whose env `evaluate` makes before it reads --drive:
# its deprecation warning is not what this probe is about
@pytest.mark.filterwarnings("ignore::micropump_env.DeprecatedTaskWarning")
@pytest.mark.parametrize("content", ["[0.1, 0.2]", "{\"best_x\": \"abc\"}", "not json"])
def test_probe_best_json_that_is_no_object(content, tmp_path, capsys):
    bad = tmp_path / "best.json"
    bad.write_text(content)
    for argv, option in (
            (["optimize", "cmaes", "--x0", str(bad), "--out", str(tmp_path / "o")], "--x0"),
            (["train", "ppo", "--residual", str(bad), "--out", str(tmp_path / "t")],
             "--residual"),
            (["evaluate", TRAINED, "--drive", str(bad)], "--drive"),
            (["thermal", "flux", "--drive", f"x={bad}"], "--drive")):
        assert main(argv) == 2, argv
        err = one_line_err(capsys)
        assert f"{option} {bad}: not a best.json of micropump optimize" in err, err


def test_probe_cmaes_checkpoint_with_a_damaged_body(tmp_path, capsys):
    from agents.cmaes import CMAES_MANIFEST, MAGIC
    from solvers.io import run_folder

    d = tmp_path / "run"
    d.mkdir()
    with run_folder(str(d), "cmaes", CMAES_MANIFEST):  # marks the folder as a CMA-ES run's
        pass
    for state in ({"magic": MAGIC, "config": {}, "es": b"\x80\x04garbage", "noise": None,
                   "restart": 0, "restart_state": {}, "complete": 0, "log": []},
                  {"magic": MAGIC, "config": {}}):
        (d / "checkpoint.pkl").write_bytes(pickle.dumps(state))
        assert main(["optimize", "cmaes", "--resume", "--budget", "4", "--out", str(d)]) == 2
        err = one_line_err(capsys)
        # no record beside it: refused unread (a record and its hash decide, never a pickle)
        assert f"checkpoint {str(d / 'checkpoint.pkl')!r}" in err and "refused unread" in err


def test_probe_cfl_error_names_steps_per_period():
    from micropump_env.pumps import PeristalticConfig, PeristalticPump
    from solvers.sem import CFLError

    # 8 steps a period: past even 64 sub-steps (24 a period now runs, sub-stepped)
    pump = PeristalticPump(PeristalticConfig(case="II", steps_per_period=8, P=376.6))
    with pytest.raises(CFLError) as info:
        pump.run_periods(2)
    msg = str(info.value)
    assert "use dt" not in msg and "64 sub-steps would not" in msg
    assert "steps_per_period=8 sets dt here; steps_per_period >= 548 would pass" in msg

