"""The simulator's array backend on the command line: ``--backend {numpy,torch}``,
``--device``, ``--dtype`` on every command that builds an environment, passed through as env
arguments (nothing extra for numpy), and their errors as one line with exit 2 naming the flag.
Torch runs are case V (the quasi-steady scheme), a coarse mesh and few steps; the tests that
need torch skip without it."""

import json
import sys

import pytest

from micropump_env.cli import build_parser, commands, learn, main, options
from micropump_env.cli.contract import parameter_flags

# case V on a coarse mesh with few fluid steps per control interval: an episode of 2 periods
# takes seconds on torch (16 steps a period are unstable)
QUICK_V = {"case": "V", "N": 3, "steps_per_period": 48}


def one_line_err(capsys) -> str:
    """The command's stderr: one line, no traceback."""
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


def subparser(path: list[str]):
    """The options of ``micropump PATH...``, from the command table."""
    return commands()[tuple(path)]


def test_choices_match_the_backends():
    from solvers.backend import BACKENDS, DTYPES

    assert tuple(options.ARRAY_BACKENDS) == BACKENDS and tuple(options.DTYPES) == DTYPES
    flags = parameter_flags(build_parser())
    for name in ("backend", "device", "dtype"):
        assert flags[name] == f"--{name}"


@pytest.mark.parametrize("path", [["pump", "peristaltic"], ["pump", "gear"],
                                  ["optimize", "cmaes"], ["optimize", "gradient"],
                                  ["optimize", "open-loop"], ["sweep"], ["thermal", "flux"],
                                  ["train", "ppo"], ["evaluate"]])
def test_every_env_command_takes_backend_device_and_dtype_with_help(path):
    opts = {o: a for a in subparser(path).options for o in a.option_strings}
    for flag in ("--backend", "--device", "--dtype"):
        assert flag in opts and len(opts[flag].help) > 20, (path, flag)
        assert opts[flag].default is None  # not given: nothing passed (numpy as before)
    assert set(options.ARRAY_BACKENDS) <= set(opts["--backend"].choices)
    assert tuple(opts["--dtype"].choices) == tuple(options.DTYPES)


def test_numpy_defaults_add_nothing():
    base = dict(QUICK_V)
    for flags in ((None, None, None), ("numpy", None, None), ("numpy", "cpu", "float64")):
        assert options.backend_env_kwargs("PeristalticPump-v1", base, *flags) == QUICK_V
    assert base == QUICK_V  # a copy


@pytest.mark.parametrize("argv, flag", [
    (["--device", "cuda"], "--device 'cuda': the numpy backend runs on 'cpu' only"),
    (["--dtype", "float32"], "--dtype 'float32': the numpy backend computes in float64"),
])
def test_torch_options_without_backend_torch_are_refused(argv, flag, tmp_path, capsys):
    out = tmp_path / "f.json"
    assert main(["thermal", "flux", "--case", "V", "--out", str(out), *argv]) == 2
    err = one_line_err(capsys)
    assert err.startswith(f"micropump: error: {flag}") and "--backend 'torch'" in err
    assert not out.exists()


def test_a_backend_given_twice_with_two_values_is_refused(tmp_path, capsys):
    out = tmp_path / "cm"
    assert main(["optimize", "cmaes", "--env-kwargs", '{"backend": "numpy"}', "--backend",
                 "torch", "--out", str(out)]) == 2
    assert "given twice" in one_line_err(capsys) and not out.exists()


def test_missing_torch_is_a_clean_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` raises ImportError
    out = tmp_path / "cm"
    assert main(["optimize", "cmaes", "--env-kwargs", '{"case": "V"}', "--backend", "torch",
                 "--out", str(out)]) == 2
    err = one_line_err(capsys)
    assert err.startswith("micropump: error: --backend 'torch' needs torch: pip install")
    assert not out.exists()


def test_train_backend_values(tmp_path, capsys):
    from solvers.io import run_folder, write_json_atomic

    out = str(tmp_path / "rl")
    assert main(["train", "ppo", "--library", "sb3", "--backend", "rllib", "--out", out]) == 2
    err = capsys.readouterr().err
    assert "--backend rllib is deprecated: give --library rllib" in err
    assert "--library sb3 and rllib: give one" in err
    assert not (tmp_path / "rl").exists()
    with run_folder(out, "sb3", ["meta.json"]):
        write_json_atomic(f"{out}/meta.json", {"algo": "ppo", "env_id": "PeristalticPump-v1",
                                               "env_kwargs": {}, "seed": 0})
    assert main(["train", "ppo", "--resume", out, "--backend", "torch"]) == 2
    assert "--backend and --resume: a resumed run keeps the options" in one_line_err(capsys)


def test_a_torch_refusal_names_the_flag():
    import argparse

    msg = "scheme='projection': the torch backend steps the quasi_steady scheme only"
    torch_args = argparse.Namespace(backend="torch")
    assert options.backend_context(torch_args, msg) == f"--backend torch: {msg}"
    assert options.backend_context(argparse.Namespace(backend=["sb3", "torch"]), msg).startswith(
        "--backend torch: ")
    for args, m in ((torch_args, msg + "; or --backend 'numpy'"),  # names the flag already
                    (argparse.Namespace(backend=None), msg),  # torch not chosen by a flag
                    (torch_args, "budget=0: must be a positive number")):
        assert options.backend_context(args, m) == m


def test_evaluate_replaces_the_trainings_backend():
    def kw(argv):
        return learn.evaluate_env_kwargs(build_parser().parse_args(["evaluate", "M", *argv]))

    assert kw([]) is None  # the training's configuration as it is
    assert kw(["--env-kwargs", '{"case": "V"}']) == {"case": "V"}
    # a backend replaces all three (a torch training's device and dtype go with it)
    assert kw(["--backend", "numpy"]) == {"backend": "numpy", "device": None,
                                          "dtype": "float64"}
    assert kw(["--dtype", "float32"]) == {"dtype": "float32"}  # that of a torch training
    with pytest.raises(ValueError, match="given twice"):
        kw(["--env-kwargs", '{"backend": "torch"}', "--backend", "numpy"])
    with pytest.raises(ValueError, match="dtype='float32': the numpy backend"):
        kw(["--backend", "numpy", "--dtype", "float32"])


def test_gradient_commands_need_torch(tmp_path, capsys):
    for method in ("gradient", "open-loop"):
        out = tmp_path / method
        assert main(["optimize", method, "--env-kwargs", '{"case": "V"}', "--backend", "numpy",
                     "--out", str(out)]) == 2
        assert "needs --backend torch" in one_line_err(capsys) and not out.exists()


# -- with torch ----------------------------------------------------------------------------------
def flux(tmp_path, capsys, name: str, *flags: str) -> dict:
    out = tmp_path / f"{name}.json"
    assert main(["thermal", "flux", "--case", "V", "--peclet", "inf", "--seeds", "1",
                 "--periods", "2", "--steps-per-period", "48", "--out", str(out), "--json",
                 *flags]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == printed
    return printed


def test_thermal_flux_on_torch_matches_numpy_and_runs_in_float32(tmp_path, capsys):
    pytest.importorskip("torch")
    ref = flux(tmp_path, capsys, "numpy")
    t64 = flux(tmp_path, capsys, "torch", "--backend", "torch", "--device", "cpu")
    t32 = flux(tmp_path, capsys, "torch32", "--backend", "torch", "--dtype", "float32")
    q, q64, q32 = (r["rows"][0]["mean"] for r in (ref, t64, t32))
    assert q64 == pytest.approx(q, rel=1e-10, abs=0)
    assert q32 == pytest.approx(q, rel=1e-3) and q32 != q64  # float32 was used (7e-5)
    assert "--backend" not in ref["command"]  # the numpy default: nothing added
    assert t32["command"].endswith("--backend torch --dtype float32")
    assert t64["command"].endswith("--backend torch")  # cpu is the default device


def test_pump_on_torch_matches_numpy(capsys):
    pytest.importorskip("torch")
    argv = ["pump", "peristaltic", "--case", "V", "--periods", "2", "--json"]
    runs = []
    for flags in ([], ["--backend", "torch"]):
        assert main([*argv, *flags]) == 0
        runs.append(json.loads(capsys.readouterr().out))
    ref, got = runs
    assert got.keys() == ref.keys()
    for k in ("Q_over_a3omega", "amplitude", "P"):
        assert got[k] == pytest.approx(ref[k], rel=1e-10, abs=0), k


@pytest.mark.parametrize("device, says", [("foo", "not a torch device"),
                                          ("cuda:99", ""),
                                          ("meta", "the simulator computes with torch on "
                                                   "cpu or cuda devices only")])
def test_a_bad_device_is_refused_before_any_work(device, says, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    if device.startswith("cuda") and torch.cuda.device_count() > 99:
        pytest.skip("a machine with 100 CUDA devices")
    out = tmp_path / "out"
    for argv in (["thermal", "flux", "--case", "V", "--backend", "torch", "--out", str(out)],
                 ["pump", "peristaltic", "--case", "V", "--backend", "torch"],
                 ["optimize", "cmaes", "--env-kwargs", '{"case": "V"}', "--backend", "torch",
                  "--out", str(out)],
                 ["optimize", "gradient", "--env-kwargs", '{"case": "V"}', "--out", str(out)],
                 ["train", "ppo", "--backend", "torch", "--out", str(out)]):
        assert main([*argv, "--device", device]) == 2
        err = one_line_err(capsys)
        assert err.startswith(f"micropump: error: --device '{device}': {says}"), err
        assert not out.exists()


def unsupported_on_torch() -> dict:
    """A configuration that the torch backend refuses (the core's ValueError), from a list of
    what it did not step when this test was written; the test skips once it steps them all."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    for extra in ({"peclet": 30.0}, {"dipole": "stresslet"}, {"hold": "penalty"}):
        kw = {**QUICK_V, **extra}
        try:
            gym.make("PeristalticPump-v1", backend="torch", **kw).close()
        except ValueError as exc:
            if "torch backend" in str(exc):
                return kw
    pytest.skip("the torch backend steps every configuration of the list")


def test_a_configuration_torch_does_not_step_is_refused_naming_the_flag(tmp_path, capsys):
    pytest.importorskip("torch")
    kw = unsupported_on_torch()
    out = tmp_path / "cm"
    assert main(["optimize", "cmaes", "--env-kwargs", json.dumps(kw), "--budget", "2",
                 "--backend", "torch", "--out", str(out)]) == 2
    err = one_line_err(capsys)
    # the core's reason, naming the flag: its own advice (--backend 'numpy'), else a prefix
    assert err.startswith("micropump: error: ") and "torch backend" in err
    assert err.startswith("micropump: error: --backend torch: ") or "--backend 'numpy'" in err
    assert not (out / "best.json").exists()


def test_rllib_training_refuses_torch(tmp_path, capsys):
    pytest.importorskip("torch")
    out = tmp_path / "rl"
    assert main(["train", "ppo", "--library", "rllib", "--backend", "torch", "--case", "V",
                 "--out", str(out)]) == 2
    assert "RLlib training steps its env runners on the numpy simulator" in \
        one_line_err(capsys)
    assert not out.exists()


def test_open_loop_runs_in_float32(tmp_path, capsys):
    pytest.importorskip("torch")
    out = tmp_path / "ol"
    assert main(["optimize", "open-loop", "--env-kwargs", json.dumps(QUICK_V), "--intervals",
                 "2", "--budget", "2", "--dtype", "float32", "--out", str(out), "--json"]) == 0
    res = json.loads((out / "actions.json").read_text())
    # the gradient's returns (float32) confirmed on the numpy env (float64)
    assert res["return_torch"] == pytest.approx(res["return"], rel=1e-3)
    assert res["env_kwargs"] == QUICK_V  # the backend is not an env argument of the record


def test_optimize_gradient_cli_writes_a_best_json_that_evaluate_reads(tmp_path):
    pytest.importorskip("torch")
    from agents.cmaes import load_drive

    out = tmp_path / "grad"
    rc = main(["optimize", "gradient", "--env-kwargs", '{"case": "V"}', "--K", "1",
               "--budget", "2", "--out", str(out), "--json"])
    assert rc == 0
    best = json.loads((out / "best.json").read_text())
    assert best["evaluations"] == 2 and best["search"]["space"] == "wave"
    log = json.loads((out / "log.json").read_text())
    assert [r["periods_forward"] for r in log] == [2, 4]
    drive, x = load_drive(str(out / "best.json"), "PeristalticPump-v1")
    assert len(x) == drive.dim


def test_open_loop_cli_optimizes_free_actions(tmp_path):
    pytest.importorskip("torch")
    import numpy as np

    out = tmp_path / "ol"
    assert main(["optimize", "open-loop", "--env-kwargs", '{"case": "V"}', "--intervals", "3",
                 "--budget", "2", "--out", str(out), "--json"]) == 0
    res = json.loads((out / "actions.json").read_text())
    assert np.asarray(res["actions"]).shape == (3, 6)
    assert np.all(np.abs(res["actions"]) <= 1.0)
    # the best evaluation is at least the first (float32 actions on the numpy env: 1e-6)
    assert res["return"] >= res["initial_return"] - 1e-6 * abs(res["initial_return"])
    assert (out / "actions.png").stat().st_size > 10_000
    assert main(["optimize", "open-loop", "--initial", "sideways", "--out",
                 str(tmp_path / "bad")]) == 2
