"""Every bad input a one-line error (exit 2), every interruption a clean exit (130) that keeps
what was finished, every output folder locked against a second run and cleared of orphaned
temporary files. docs/reliability.md records the same cases."""

import csv
import importlib
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from micropump_env.cli import main


def one_line_err(capsys) -> str:
    """The command's stderr: one line, no traceback."""
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


def interruptible_main(argv: list[str]) -> int:
    """``main``, failing the test (instead of stopping the session) if Ctrl-C escapes it."""
    try:
        return main(argv)
    except KeyboardInterrupt:
        pytest.fail("KeyboardInterrupt escaped main")


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# -- 1. evaluate ------------------------------------------------------------------------------
@pytest.fixture
def trained(tiny_ppo_run):
    """A tiny PPO model (64 steps, one env, the tiny pump of conftest.py): model.zip,
    vecnormalize.pkl, meta.json, best/, checkpoints/. Shared by the session: read only."""
    return tiny_ppo_run


@pytest.fixture
def model_copy(trained, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(trained, out)
    return out


@pytest.mark.parametrize("n", ["0", "-2"])
def test_evaluate_refuses_episode_count(trained, n, capsys):
    assert main(["evaluate", str(trained), "--episodes", n]) == 2
    assert f"--episodes {n}: must be a positive number of episodes" in one_line_err(capsys)


# the statistics as data (vecnormalize.json) and their refusals: tests/test_untrusted.py


@pytest.mark.parametrize("field, value, match", [
    ("env_id", "Nope-v0", "env id 'Nope-v0': unknown; valid ids"),
    ("algo", "dqn", "algorithm 'dqn': must be one of"),
    ("algo", "sac", "not a SAC model"),
])
def test_evaluate_foreign_meta(model_copy, field, value, match, capsys):
    meta = json.loads((model_copy / "meta.json").read_text())
    meta[field] = value
    (model_copy / "meta.json").write_text(json.dumps(meta))
    assert main(["evaluate", str(model_copy)]) == 2
    assert match in one_line_err(capsys)


def test_evaluate_meta_not_json(model_copy, capsys):
    (model_copy / "meta.json").write_text("{not json")
    assert main(["evaluate", str(model_copy)]) == 2
    assert "meta.json': unreadable (JSONDecodeError" in one_line_err(capsys)


def test_evaluate_best_model_of_the_eval_callback(trained, capsys):
    best = trained / "best" / "best_model.zip"
    assert best.exists() and not (trained / "best" / "meta.json").exists()
    assert main(["evaluate", str(best), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["episodes"] == 1 and math.isfinite(res["mean_return"])
    assert res["model"] == str(best)


def test_evaluate_other_case_seeded_with_baseline_and_cmaes_drive(trained, tmp_path, capsys):
    from agents.waveforms import WaveDrive

    best = tmp_path / "best.json"
    best.write_text(json.dumps({"best_x": WaveDrive(n=6, K=3).baseline().tolist()}))
    # case V on the training's order N = 2 (its 32 steps a period are too few for case V's
    # Stokes flow: the case's own number instead)
    argv = ["evaluate", str(trained), "--episodes", "2", "--seed", "5", "--env-kwargs",
            '{"case": "V", "P": 4.17e5, "steps_per_period": null}', "--drive", str(best),
            "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["seeds"] == [5, 6] and len(res["returns"]) == 2
    assert res["env_kwargs"]["case"] == "V" and res["std_return"] >= 0
    assert res["over_baseline"] == pytest.approx(res["mean_return"] / res["baseline_return"])
    # the paper's wave as the "CMA-ES" drive reproduces the baseline on the same episodes
    assert res["cmaes_returns"] == pytest.approx(res["baseline_returns"], rel=1e-9)
    assert main(argv) == 0  # seeded: the same numbers again
    assert json.loads(capsys.readouterr().out)["returns"] == res["returns"]
    assert main(["evaluate", str(trained), "--env-kwargs", '{"bogus": 1}']) == 2
    assert "env_kwargs" in one_line_err(capsys)


def test_evaluate_checkpoint_with_its_own_statistics(trained, capsys):
    ckpt = next((trained / "checkpoints").glob("ppo_*_steps.zip"))
    assert main(["evaluate", str(ckpt), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["model"] == str(ckpt)


# -- 2. validate table1 -------------------------------------------------------------------------
@pytest.mark.parametrize("t", ["0", "-1", "nan", "inf"])
def test_table1_refuses_t_max(t, capsys):
    assert main(["validate", "table1", "--resolution", "coarse", "--t-max", t]) == 2
    assert "--t-max" in one_line_err(capsys)


def test_table1_reports_not_steady(capsys):
    assert main(["validate", "table1", "--resolution", "coarse", "--t-max", "2", "--json"]) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["steady_state"] is False
    assert out["restoring_force_last_rel_change"] > out["rtol_steady"]
    assert "did not reach steady state by t = 2" in cap.err and "raise --t-max" in cap.err


def test_table1_steady_state_fields():
    from micropump_env.studies.table1 import last_rel_change

    h = [{"F": [[-20.0, 0, 0], [-21.0, 0, 0]], "T": [[0, 0, -3.0], [0, 0, -3.0]]},
         {"F": [[-20.0, 0, 0], [-21.0, 0, 0]], "T": [[0, 0, -3.0], [0, 0, -3.3]]}]
    assert last_rel_change(h[:1]) is None
    assert last_rel_change(h) == pytest.approx(0.3 / 3.3)


# -- 3. one-line errors -----------------------------------------------------------------------
def test_train_zero_envs_leaves_no_folder(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "rl"
    assert main(["train", "ppo", "--n-envs", "0", "--steps", "64", "--out", str(out)]) == 2
    assert "--n-envs 0: must be a positive number of environments" in one_line_err(capsys)
    assert not out.exists()


def test_sweep_unknown_name_lists_the_valid_ones(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", "--grid", "foo=1", "--out", str(out)]) == 2
    err = one_line_err(capsys)
    assert "grid name 'foo': not a parameter of PeristalticPump-v1; valid names:" in err
    valid = err.split("valid names: ")[1].split(", ")
    assert {"W3", "nu", "trap_k", "steps_per_period"} <= set(valid)
    assert not out.exists()


def test_sweep_unknown_name_of_the_gear(tmp_path, capsys):
    assert main(["sweep", "--env", "GearPump-v1", "--grid", "trap_k=1", "--out",
                 str(tmp_path / "g")]) == 2
    err = one_line_err(capsys)
    assert "not a parameter of GearPump-v1" in err
    assert "phase_offset" in err.split("valid names: ")[1].split(", ")


@pytest.mark.parametrize("bad, good", [("steps_per_period=0", "steps_per_period=192"),
                                       ("trap_k=-100", "trap_k=177.65")])
def test_sweep_bad_pump_value_keeps_the_other_rows(bad, good, tmp_path, capsys):
    name, bad_v = bad.split("=")
    good_v = good.split("=")[1]
    out = tmp_path / "sw"
    assert main(["sweep", "--grid", f"{name}={bad_v},{good_v}", "--out", str(out)]) == 2
    err = one_line_err(capsys)
    assert f"1 of 2 sweep points failed: {name}={float(bad_v):g} (" in err
    rows = read_csv(out / "sweep.csv")
    assert [float(r[name]) for r in rows] == [float(bad_v), float(good_v)]
    assert rows[0]["ok"] == "False" and name in rows[0]["error"]
    assert rows[1]["ok"] == "True" and rows[1]["error"] == ""
    assert float(rows[1]["Q_over_a3omega"]) > 0


def _out_argv(cmd: str, out: str) -> list[str]:
    return {"sweep": ["sweep", "--grid", "W3=4", "--out", out],
            "cmaes": ["optimize", "cmaes", "--budget", "4", "--popsize", "4", "--out", out],
            "train": ["train", "ppo", "--steps", "64", "--n-envs", "1", "--out", out],
            "reproduce": ["reproduce", "--periods", "2", "--no-progress", "--out", out]}[cmd]


@pytest.mark.parametrize("cmd", ["sweep", "cmaes", "train", "reproduce"])
def test_out_below_a_regular_file(cmd, tmp_path, capsys):
    if cmd == "train":
        pytest.importorskip("stable_baselines3")
    f = tmp_path / "file"
    f.write_text("x")
    out = str(f / "sub")
    assert main(_out_argv(cmd, out)) == 2
    err = one_line_err(capsys)
    assert f"output folder {out!r}: cannot create or write it (Not a directory)" in err
    assert f.read_text() == "x"


def test_out_is_a_regular_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_bytes(b"keep")
    assert main(_out_argv("sweep", str(f))) == 2
    assert "exists and is not a folder" in one_line_err(capsys)
    assert f.read_bytes() == b"keep"


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="root writes into read-only folders")
def test_out_in_a_read_only_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert main(_out_argv("sweep", str(ro / "sw"))) == 2
        assert "cannot create or write it (Permission denied)" in one_line_err(capsys)
    finally:
        ro.chmod(0o755)


def test_unwritable_plot_path(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["mesh", "lobed", "--N", "2", "--plot", str(f / "m.png")]) == 2
    err = one_line_err(capsys)
    assert f"--plot {f / 'm.png'}: {f} is not a folder" in err


@pytest.mark.parametrize("n", ["0", "1"])
def test_reproduce_refuses_periods(n, tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["reproduce", "--periods", n, "--no-progress", "--out", str(out)]) == 2
    assert f"--periods {n}: need an integer >= 2" in one_line_err(capsys)
    assert not out.exists()


@pytest.mark.parametrize("opt, value, match", [
    ("--popsize", "0", "--popsize 0: must be an integer >= 2"),
    ("--popsize", "1", "--popsize 1: must be an integer >= 2"),
    ("--popsize", "-3", "--popsize -3: must be an integer >= 2"),
    ("--restarts", "-1", "--restarts -1: must be an integer >= 0"),
    ("--power-budget", "inf", "--power-budget inf: must be a finite number > 0"),
    ("--power-budget", "nan", "--power-budget nan: must be a finite number > 0"),
    ("--sigma0", "0", "--sigma0 0.0: must be a finite number > 0"),
    ("--workers", "0", "--workers 0: must be a positive number of workers"),
    ("--env-kwargs", "[1]", "argument --env-kwargs: invalid JSON object value: '[1]'"),
    ("--env-kwargs", '{"case": NaN}', "argument --env-kwargs: invalid JSON object value"),
    ("--x0", "missing.json", "--x0 missing.json: no such file"),
    ("--env-kwargs", '{"bogus": 1}', "--env-kwargs: 'bogus': not a parameter of "),
])
def test_cmaes_refuses_option(opt, value, match, tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["optimize", "cmaes", "--budget", "4", opt, value, "--out", str(out)]) == 2
    assert match in one_line_err(capsys)
    assert not out.exists()


def test_cmaes_refuses_a_start_drive_of_another_space(tmp_path, capsys):
    best = tmp_path / "best.json"
    best.write_text('{"best_x": [1.0, 0.25, 0.0]}')
    out = tmp_path / "c"
    assert main(["optimize", "cmaes", "--budget", "4", "--x0", str(best), "--out",
                 str(out)]) == 2
    assert "--x0: a drive of 11 parameters is needed for the wave space with K = 1, got 3" in \
        one_line_err(capsys)
    assert not out.exists()


# -- Ctrl-C -------------------------------------------------------------------------------------
def ctrl_c(style: str):
    """Ctrl-C as Python raises it, or as a numba kernel hands it back."""
    if style == "plain":
        raise KeyboardInterrupt
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as exc:
        raise SystemError("CPUDispatcher(<function advection>) returned a result with an "
                          "exception set") from exc


def test_ctrl_c_in_cmaes_keeps_the_checkpoint(tmp_path, capsys, monkeypatch):
    from agents.evaluators import SerialEvaluator

    calls = []
    real = SerialEvaluator.map

    def interrupted_map(self, fn, xs):
        calls.append(len(xs))
        if len(calls) == 2:  # Ctrl-C in the second generation, inside a numba kernel
            ctrl_c("numba")
        return real(self, fn, xs)

    monkeypatch.setattr(SerialEvaluator, "map", interrupted_map)
    out = tmp_path / "c"
    assert interruptible_main(["optimize", "cmaes", "--budget", "8", "--popsize", "4",
                               "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == (f"micropump: interrupted; partial results in {out} "
                                            "(continue with --resume and the same arguments)")
    assert len(json.loads((out / "log.json").read_text())) == 4
    assert (out / "checkpoint.pkl").exists() and not (out / "best.json").exists()


@pytest.mark.parametrize("style", ["plain", "numba"])
def test_ctrl_c_in_sweep_keeps_finished_rows(style, tmp_path, capsys, monkeypatch):
    from agents.evaluators import DriveObjective

    calls = []
    real = DriveObjective.__call__

    def interrupted(self, x):
        calls.append(1)
        if len(calls) == 2:
            ctrl_c(style)
        return real(self, x)

    monkeypatch.setattr(DriveObjective, "__call__", interrupted)
    out = tmp_path / "sw"
    assert interruptible_main(["sweep", "--grid", "W3=4,6", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == f"micropump: interrupted; partial results in {out}"
    rows = read_csv(out / "sweep.csv")
    assert [float(r["W3"]) for r in rows] == [4.0] and rows[0]["ok"] == "True"


def test_ctrl_c_without_results(capsys, monkeypatch):
    import micropump_env.studies as studies

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(studies, "run_table1", interrupted)
    assert interruptible_main(["validate", "table1"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "micropump: interrupted; no results written"


def test_ctrl_c_in_train_saves_the_model(tmp_path, capsys, monkeypatch):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    def interrupted(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(PPO, "learn", interrupted)
    out = tmp_path / "rl"
    assert interruptible_main(["train", "ppo", "--steps", "64", "--n-envs", "1", "--out",
                               str(out), "--json"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == (f"micropump: interrupted; partial results in {out} "
                                            f"(continue with --resume {out})")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["interrupted"] is True and meta["steps_done"] == 0
    assert (out / "model.zip").exists() and (out / "vecnormalize.pkl").exists()


def test_ctrl_c_in_reproduce_keeps_the_finished_rows(tmp_path, capsys, monkeypatch):
    rep = importlib.import_module("micropump_env.studies.reproduce")
    calls = []

    def case(case, preset, periods=4, **over):
        calls.append(case)
        if len(calls) == 2:
            ctrl_c("numba")
        return None, {"case": case, "Q_over_a3omega": 1.0, "t": [0.0], "Q": [1.0]}

    monkeypatch.setattr(rep, "peristaltic_case", case)
    out = tmp_path / "rep"
    assert interruptible_main(["reproduce", "--periods", "2", "--no-progress", "--out",
                               str(out)]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == f"micropump: interrupted; partial results in {out}"
    partial = json.loads((out / "partial.json").read_text())
    assert partial["complete"] is False
    assert partial["table2"] == [{"case": calls[0], "Q_over_a3omega": 1.0}]
    assert not (out / "report.md").exists() and not (out / "results.json").exists()


# -- 4. reproduce refuses a folder with a report, before computing ------------------------------
@pytest.mark.parametrize("name", ["report.md", "results.json"])
def test_reproduce_refuses_a_folder_with_a_report(name, tmp_path, capsys, monkeypatch):
    rep = importlib.import_module("micropump_env.studies.reproduce")

    def never(*a, **k):
        raise AssertionError("reproduce computed before refusing the folder")

    monkeypatch.setattr(rep, "peristaltic_case", never)
    from solvers.io import run_folder

    out = tmp_path / "rep"
    with run_folder(str(out), "reproduce", rep.MANIFEST):  # a reproduce run's folder
        (out / name).write_bytes(b"# the earlier report\n")
    assert main(["reproduce", "--no-progress", "--out", str(out)]) == 2
    err = one_line_err(capsys)
    assert f"{str(out)!r} already holds a report ({name})" in err
    assert (out / name).read_bytes() == b"# the earlier report\n"
    # the same file in a folder no run wrote: refused as the user's own
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / name).write_bytes(b"# my notes\n")
    assert main(["reproduce", "--no-progress", "--out", str(mine)]) == 2
    assert f"holds files that no micropump reproduce run wrote ({name})" in one_line_err(capsys)
    assert sorted(os.listdir(mine)) == [name]


# -- 5. a sweep with a bad point keeps the good ones -------------------------------------------
def test_sweep_bad_point_recorded_others_kept(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", "--grid", "W3=4,-1", "--out", str(out)]) == 2
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("micropump: error: 1 of 2 sweep points failed: W3=-1 (ValueError: "
                          "W3=-1.0")
    rows = read_csv(out / "sweep.csv")
    assert list(rows[0]) == ["W3", "Q_over_a3omega", "mean_power", "ok", "error"]
    good, bad = rows
    assert float(good["W3"]) == 4.0 and good["ok"] == "True" and good["error"] == ""
    assert float(good["Q_over_a3omega"]) > 0 and float(good["mean_power"]) > 0
    assert float(bad["W3"]) == -1.0 and bad["ok"] == "False" and "W3=-1.0" in bad["error"]
    assert math.isnan(float(bad["Q_over_a3omega"]))
    assert (out / "sweep.png").exists()
    printed = json.loads(cap.out)  # valid JSON: no NaN
    assert printed["rows"][1]["Q_over_a3omega"] is None


# -- 6. one run per output folder ----------------------------------------------------------------
@pytest.mark.parametrize("cmd", ["sweep", "cmaes", "train", "reproduce"])
def test_second_run_into_a_locked_folder_is_refused(cmd, tmp_path, capsys, monkeypatch):
    """Another FileLock object on OUT/.lock (as another run holds it) refuses the command."""
    from filelock import FileLock

    if cmd == "train":
        pytest.importorskip("stable_baselines3")
    if cmd == "reproduce":
        rep = importlib.import_module("micropump_env.studies.reproduce")
        monkeypatch.setattr(rep, "peristaltic_case", lambda *a, **k: 1 / 0)
    out = tmp_path / "o"
    out.mkdir()
    lock = FileLock(str(out / ".lock"), timeout=0)
    lock.acquire()
    try:
        assert main(_out_argv(cmd, str(out))) == 2
    finally:
        lock.release()
    err = one_line_err(capsys)
    assert f"output folder {str(out)!r} is in use by another run" in err
    assert sorted(os.listdir(out)) == [".lock"]  # nothing written


def test_lock_held_by_another_process(tmp_path, capsys):
    from solvers.io import exclusive_folder

    out = tmp_path / "o"
    code = textwrap.dedent(f"""
        import sys, time
        from solvers.io import exclusive_folder
        with exclusive_folder({str(out)!r}):
            print("locked", flush=True)
            time.sleep(120)
    """)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                         cwd=root)
    try:
        assert p.stdout.readline().strip() == "locked"
        assert main(_out_argv("sweep", str(out))) == 2
        assert "is in use by another run" in one_line_err(capsys)
        assert not (out / "sweep.csv").exists()
    finally:
        p.kill()  # a killed run releases its lock
        p.wait()
    with exclusive_folder(str(out)):
        pass


# -- 7. orphaned temporary files ------------------------------------------------------------------
def test_orphaned_tmp_files_removed_by_the_next_run(tmp_path, capsys):
    from agents.sweep import MANIFEST
    from solvers.io import run_folder

    out = tmp_path / "sw"
    with run_folder(str(out), "sweep", MANIFEST):  # a sweep killed in its first write
        (out / ".tmp-abc").write_bytes(b"half a file")
        (out / ".tmp-dir").mkdir()
    assert main(["sweep", "--grid", "W3=4", "--out", str(out)]) == 0
    assert not (out / ".tmp-abc").exists() and not (out / ".tmp-dir").exists()
    # a .tmp- file in a folder that is not a run folder is the user's: refused, kept
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / ".tmp-abc").write_bytes(b"mine")
    assert main(["sweep", "--grid", "W3=4", "--out", str(mine)]) == 2
    assert "holds files that no micropump sweep run wrote (.tmp-abc)" in one_line_err(capsys)
    assert (mine / ".tmp-abc").read_bytes() == b"mine"


def test_clean_orphans_and_resume_clears_them(tmp_path, capsys):
    from solvers.io import clean_orphans

    d = tmp_path / "d"
    d.mkdir()
    for n in (".tmp-1", ".tmp-2.png", "keep.json", ".lock"):
        (d / n).write_text("")
    assert clean_orphans(str(d)) == [".tmp-1", ".tmp-2.png"]
    assert sorted(os.listdir(d)) == [".lock", "keep.json"]
    assert clean_orphans(str(tmp_path / "missing")) == []
    # a resume into a run folder with no checkpoint: refused before the lock, nothing removed
    from agents.cmaes import CMAES_MANIFEST
    from solvers.io import run_folder

    run = tmp_path / "run"
    with run_folder(str(run), "cmaes", CMAES_MANIFEST):
        (run / ".tmp-3").write_text("")
    assert main(["optimize", "cmaes", "--budget", "4", "--resume", "--out", str(run)]) == 2
    assert "checkpoint.pkl': no such file" in one_line_err(capsys)
    assert (run / ".tmp-3").exists()
