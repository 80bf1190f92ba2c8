"""The command contract, by enumeration: every subcommand registered in the command table
(``micropump_env.cli.commands()``, read from the parser) gets the same battery of hostile
inputs, each item applied where the command's declaration says it applies (a run folder, a
resume, a seed, environment arguments, ``--json``). A new command is covered without a new
test; one that needs an input this file does not know fails here, asking for it.
docs/reliability.md has the table of commands x items."""

from __future__ import annotations

import json
import math
import os
import signal

import pytest

import micropump_env
from micropump_env.cli import commands, main
from solvers.io import LOCK_NAME, run_folder, write_json_atomic

LEAVES = commands()
WORDS = sorted(LEAVES)

# what a command's required options and positionals take here (by dest); a new command with
# a required input not listed fails test_every_required_input_is_known
REQUIRED = {"grid": ["W3=4"], "out": ["{tmp}/out"], "model": ["{tmp}/no-model"],
            "runs": ["{tmp}/no-run"]}
# the checkpoint a resume of each run kind reads (damaged in the battery)
CHECKPOINT = {"cmaes": "checkpoint.pkl", "apg": "checkpoint.pt", "sb3": "meta.json"}
# an argv per command that runs for seconds at least (interrupted by a signal in the battery);
# not here: mesh lobed and thermal units (done within a second), evaluate and leaderboard
# (their inputs are trained folders: tests/test_untrusted.py, tests/test_leaderboard.py)
LONG = {("validate", "poiseuille"): ["--march", "--N", "10"],
        ("validate", "table1"): [], ("validate", "thermal"): [],
        ("pump", "peristaltic"): ["--periods", "200"], ("pump", "gear"): ["--periods", "200"],
        ("thermal", "flux"): ["--seeds", "200"], ("reproduce",): ["--periods", "200"],
        ("sweep",): ["--periods", "200"], ("optimize", "cmaes"): ["--budget", "5000"],
        ("optimize", "gradient"): ["--budget", "5000"],
        ("optimize", "open-loop"): ["--budget", "5000"],
        ("train", "ppo"): ["--steps", "1000000", "--n-envs", "1"],
        ("train", "sac"): ["--steps", "1000000", "--n-envs", "1"],
        ("train", "apg"): ["--steps", "1000000"]}
QUICK_JSON = {("mesh", "lobed"): ["--N", "2"], ("thermal", "units"): []}
SIGNAL_AFTER_S = 1.0  # the signal comes this long after the command starts


def opts(words) -> dict:
    return {a.dest: a for a in LEAVES[words].options}


def argv_of(words, tmp_path, *more) -> list[str]:
    """``micropump WORDS`` with its required inputs (``REQUIRED``) and ``more``."""
    out = list(words)
    for a in LEAVES[words].options:
        if a.required or not a.option_strings:
            vals = [v.format(tmp=tmp_path) for v in REQUIRED[a.dest]]
            out += vals if not a.option_strings else [a.option_strings[0], *vals]
    return [*out, *more]


def folder_flag(words) -> str:
    return max(opts(words)[LEAVES[words].command.folder.option].option_strings, key=len)


def with_(pred):
    return [w for w in WORDS if pred(LEAVES[w])] or pytest.skip("no such command")


def tree(d) -> dict:
    """Every file below ``d`` with its bytes (a folder's contents, to compare)."""
    out = {}
    for root, _, files in os.walk(d):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, d)] = open(p, "rb").read()
    return out


def refused(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("micropump: error: "), err
    return err


FOLDER = with_(lambda leaf: leaf.command.folder is not None)
RESUMES = with_(lambda leaf: leaf.command.folder is not None
                and leaf.command.folder.resume is not None)
SEEDED = with_(lambda leaf: any(a.dest == "seed" for a in leaf.options))
ENV_KW = with_(lambda leaf: leaf.command.env is not None
               and any(a.dest == "env_kwargs" for a in leaf.options))


def test_the_table_is_enumerated():
    """The battery walks the parser's commands: every word path of ``micropump --help``."""
    assert len(WORDS) >= 18 and ("optimize", "open-loop") in WORDS and ("train", "apg") in WORDS
    for w in WORDS:
        leaf = LEAVES[w]
        assert leaf.parser.prog.endswith(" ".join(w)) and leaf.command.help


def test_every_required_input_is_known():
    for w in WORDS:
        for a in LEAVES[w].options:
            if a.required or not a.option_strings:
                assert a.dest in REQUIRED, f"{w}: add the required {a.dest} to REQUIRED"


@pytest.mark.parametrize("words", FOLDER, ids=" ".join)
def test_a_users_folder_is_refused_bytes_unchanged(words, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my own file")
    before = tree(out)
    assert main(argv_of(words, tmp_path, folder_flag(words), str(out))) == 2
    assert "holds files that no micropump" in refused(capsys)
    assert tree(out) == before and sorted(os.listdir(out)) == ["notes.txt"]


@pytest.mark.parametrize("words", FOLDER, ids=" ".join)
def test_out_empty_and_out_a_file_are_refused(words, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv_of(words, tmp_path, folder_flag(words), "")) == 2
    assert "'': empty" in refused(capsys)
    f = tmp_path / "file"
    f.write_text("x")
    assert main(argv_of(words, tmp_path, folder_flag(words), str(f))) == 2
    assert "exists and is not a folder" in refused(capsys)
    assert sorted(os.listdir(tmp_path)) == ["file"] and f.read_text() == "x"


@pytest.mark.parametrize("words", FOLDER, ids=" ".join)
def test_a_second_run_into_a_run_folder_is_refused(words, tmp_path, capsys):
    spec = LEAVES[words].command.folder
    out = tmp_path / "run"
    with run_folder(str(out), spec.kind, ["result.json"]):
        write_json_atomic(str(out / "result.json"), {"done": True})
    before = tree(out)
    code = main(argv_of(words, tmp_path, folder_flag(words), str(out)))
    if spec.kind == "leaderboard":  # its folder is its cache: reused, never a second run
        assert code == 2 and "no-run" in refused(capsys)
    else:
        assert code == 2 and "already holds" in refused(capsys)
    assert tree(out) == before


@pytest.mark.parametrize("words", FOLDER, ids=" ".join)
def test_two_at_once_the_second_is_refused(words, tmp_path, capsys):
    from filelock import FileLock

    out = tmp_path / "run"
    out.mkdir()
    with FileLock(str(out / LOCK_NAME), timeout=0):  # another run holds the folder
        assert main(argv_of(words, tmp_path, folder_flag(words), str(out))) == 2
    assert "in use by another run" in refused(capsys)
    assert os.listdir(out) == [LOCK_NAME]


def resume_argv(words, tmp_path, folder) -> list[str]:
    spec = LEAVES[words].command.folder
    flag = max(opts(words)[spec.resume].option_strings, key=len)
    if spec.resume_is_folder:
        return argv_of(words, tmp_path, flag, str(folder))
    return argv_of(words, tmp_path, flag, folder_flag(words), str(folder))


@pytest.mark.parametrize("words", RESUMES, ids=" ".join)
def test_resume_without_a_checkpoint_or_with_a_damaged_one(words, tmp_path, capsys):
    spec = LEAVES[words].command.folder
    out = tmp_path / "run"
    with run_folder(str(out), spec.kind, ["progress.jsonl"]):  # a run that saved no checkpoint
        (out / "progress.jsonl").write_text("")
    assert main(resume_argv(words, tmp_path, out)) == 2
    refused(capsys)
    (out / CHECKPOINT[spec.kind]).write_bytes(b"\x80\x04not what was saved")
    before = tree(out)
    assert main(resume_argv(words, tmp_path, out)) == 2
    refused(capsys)
    assert tree(out) == before
    assert main(resume_argv(words, tmp_path, tmp_path / "nothing")) == 2  # no such folder
    refused(capsys)
    (tmp_path / "unmarked").mkdir()
    (tmp_path / "unmarked" / CHECKPOINT[spec.kind]).write_bytes(b"x")
    assert main(resume_argv(words, tmp_path, tmp_path / "unmarked")) == 2
    assert "marked" in refused(capsys)


@pytest.mark.parametrize("words", RESUMES, ids=" ".join)
def test_resume_with_conflicting_options_is_refused_by_name(words, tmp_path, capsys):
    spec = LEAVES[words].command.folder
    if spec.recorded is None:  # the library compares the options with its JSON record
        pytest.skip(f"{' '.join(words)}: options checked against checkpoint.json by the "
                    "library (tests/test_cmaes.py)")
    out = tmp_path / "run"
    meta = {"algo": words[-1], "env_id": "PeristalticPump-v1", "env_kwargs": {"case": "II"},
            "seed": 0, "n_envs": 2, "vec_env": "batched", "lr": 0.003, "num_envs": 8}
    with run_folder(str(out), spec.kind, ["meta.json"]):
        write_json_atomic(str(out / "meta.json"), meta)
    before = tree(out)
    assert main(resume_argv(words, tmp_path, out) + ["--seed", "7"]) == 2
    err = refused(capsys)
    assert "--seed 7 and --resume" in err or "--seed 7 differs" in err, err
    assert main(resume_argv(words, tmp_path, out) + ["--env-kwargs", '{"case": "V"}']) == 2
    assert "--env-kwargs" in refused(capsys)
    assert tree(out) == before


def test_resume_of_another_algorithm_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    with run_folder(str(out), "sb3", ["meta.json"]):
        write_json_atomic(str(out / "meta.json"), {"algo": "ppo", "env_id":
                                                   "PeristalticPump-v1", "seed": 0})
    assert main(["train", "sac", "--resume", str(out)]) == 2
    assert "the run in" in refused(capsys)


@pytest.mark.parametrize("words", SEEDED, ids=" ".join)
def test_a_negative_or_huge_seed_is_refused(words, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for seed in ("-1", str(10**23)):
        assert main(argv_of(words, tmp_path, "--seed", seed)) == 2
        assert "--seed" in refused(capsys)
    assert os.listdir(tmp_path) == []  # nothing left behind


@pytest.mark.parametrize("words", ENV_KW, ids=" ".join)
def test_unknown_env_kwargs_are_refused(words, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv_of(words, tmp_path, "--env-kwargs", '{"foo": 1}')) == 2
    err = refused(capsys)
    assert "'foo'" in err and "valid names" in err
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("words", sorted(QUICK_JSON), ids=" ".join)
def test_json_is_strict(words, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([*words, *QUICK_JSON[words], "--json"]) == 0
    out = capsys.readouterr().out

    def no_constant(name):
        raise AssertionError(f"{name} in the JSON")

    json.loads(out, parse_constant=no_constant)


def test_json_holds_null_never_nan(capsys, monkeypatch):
    import micropump_env.pumps as pumps

    monkeypatch.setattr(pumps, "thermal_parameters", lambda *a, **k: {
        "kT": math.nan, "peclet": math.inf, "rows": [1.0, -math.inf]})
    assert main(["thermal", "units", "--json"]) == 0
    out = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(c))
    assert out == {"kT": None, "peclet": None, "rows": [1.0, None]}


def test_every_json_command_is_known():
    """A command with --json either runs in test_json_is_strict or prints through the
    layer's strict printer only (the commands' modules call no json.dumps on stdout)."""
    import inspect

    from micropump_env.cli import learn, search, studies

    for mod in (learn, search, studies):
        src = inspect.getsource(mod)
        assert "print(json.dumps" not in src and "allow_nan=True" not in src


# what the commands import lazily (besides the project's own modules)
LAZY = ("torch", "matplotlib.pyplot", "tqdm", "stable_baselines3", "cma", "scipy.optimize",
        "yaml")


@pytest.fixture(scope="module")
def compiled_kernels():
    """Everything a command imports lazily imported, and the numba kernels compiled, before
    any timer: a signal landing inside a first import or a kernel's first compile (a fresh
    clone has no numba cache) leaves that module or kernel broken for the rest of this
    process (torch half-imported, matplotlib's "PolyCollection:kwdoc", numba's "no compiled
    object yet"); a command in its own process just exits."""
    import importlib
    import pkgutil

    import gymnasium as gym

    import agents
    import solvers

    for name in LAZY:
        try:
            importlib.import_module(name)
        except ImportError:  # an optional extra not installed: its commands say so
            pass
    for pkg in (agents, micropump_env, solvers):
        for mod in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if mod.name.endswith("__main__"):  # runs the console script
                continue
            try:
                importlib.import_module(mod.name)
            except ImportError:  # a module of an optional extra (RLlib without ray)
                pass

    from solvers.sem import box_mesh
    from solvers.sem.navier_stokes import NavierStokes

    for env_id, kw in (("PeristalticPump-v1", {"case": "II"}),
                       ("PeristalticPump-v1", {"case": "V"}), ("GearPump-v1", {})):
        env = gym.make(env_id, **kw)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()
    # a flow without a load of its own (the constant forcing, read-only) and with convection
    NavierStokes(box_mesh((4.0, 2.0, 2.0), (2, 2, 2), 4), 1.0, 0.01,
                 forcing=(1.0, 0.0, 0.0)).run(2)


@pytest.mark.parametrize("words", sorted(LONG), ids=" ".join)
def test_sigint_and_sigterm_stop_with_130_and_143(words, tmp_path, capsys, monkeypatch,
                                                 compiled_kernels):
    """The first signal stops the command: one line saying what it left, exit 128 + the
    signal, no traceback; a run folder holds no half-written file."""
    monkeypatch.chdir(tmp_path)
    sig = signal.SIGTERM if WORDS.index(words) % 2 else signal.SIGINT
    out = tmp_path / "run"
    more = [folder_flag(words), str(out)] if LEAVES[words].command.folder else []
    old = signal.signal(signal.SIGALRM, lambda *a: os.kill(os.getpid(), sig))
    signal.setitimer(signal.ITIMER_REAL, SIGNAL_AFTER_S)
    try:
        code = main(argv_of(words, tmp_path, *LONG[words], *more))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    err = capsys.readouterr().err.strip()
    assert code == 128 + sig, (code, err)
    assert "Traceback" not in err and err.splitlines()[-1].startswith("micropump: interrupted")
    if out.exists():
        assert not [n for n in tree(out) if os.path.basename(n).startswith(".tmp-")]


LENGTHS = [(w, dest) for w in WORDS for dest in sorted(LEAVES[w].command.lengths)]
FILES = [(w, dest) for w in WORDS for dest in LEAVES[w].command.files]


@pytest.mark.parametrize("words, dest", LENGTHS, ids=lambda v: v if isinstance(v, str)
                         else " ".join(v))
def test_a_length_past_its_limit_is_refused_with_the_reason(words, dest, tmp_path, capsys,
                                                             monkeypatch):
    monkeypatch.chdir(tmp_path)
    limit = LEAVES[words].command.lengths[dest]
    flag = max(opts(words)[dest].option_strings, key=len)
    assert main(argv_of(words, tmp_path, flag, str(limit.maximum + 1))) == 2
    err = refused(capsys)
    assert f"{flag} {limit.maximum + 1}: at most {limit.maximum:,}" in err and limit.why in err
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("words, dest", FILES, ids=lambda v: v if isinstance(v, str)
                         else " ".join(v))
def test_an_output_file_that_cannot_be_written_is_refused_first(words, dest, tmp_path, capsys):
    flag = max(opts(words)[dest].option_strings, key=len)
    f = tmp_path / "file"
    f.write_text("x")
    for bad in ("", str(tmp_path), str(f / "below.png")):
        assert main(argv_of(words, tmp_path, flag, bad)) == 2
        assert flag in refused(capsys)
    assert sorted(os.listdir(tmp_path)) == ["file"] and f.read_text() == "x"


def test_probe_a_checkpoints_symlink_does_not_lead_deletes_outside_the_run(tmp_path):
    """Probe: a ``checkpoints/`` that is a symbolic link made the next run of the folder
    remove ``.tmp-*`` files outside it."""
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / ".tmp-precious").write_text("not the run's")
    run = tmp_path / "run"
    with run_folder(str(run), "sb3", ["meta.json", "checkpoints/"]):
        (run / "meta.json").write_text("{}")
    (run / "checkpoints").symlink_to(outside)
    with run_folder(str(run), "sb3", ["meta.json", "checkpoints/"], new=False):
        pass
    assert (outside / ".tmp-precious").read_text() == "not the run's"


def test_the_layers_lock_is_shared_by_the_library_in_its_thread_only(tmp_path):
    """The layer locks a run folder around the library call; the library's own run folder
    inside it shares the lock (one thread), while any other holder is refused."""
    import threading

    from solvers.io import FolderLockedError, exclusive_folder

    out = tmp_path / "run"
    seen = []

    def other_thread():
        try:
            with exclusive_folder(str(out)):
                seen.append("entered")
        except FolderLockedError:
            seen.append("refused")

    with exclusive_folder(str(out)):
        with run_folder(str(out), "sweep", ["sweep.csv"]):  # the library's, nested
            (out / "sweep.csv").write_text("W3\n4\n")
        t = threading.Thread(target=other_thread)
        t.start()
        t.join()
        assert seen == ["refused"]
    with exclusive_folder(str(out)):  # released once the outer block ends
        pass
    assert (out / "sweep.csv").read_text() == "W3\n4\n"


@pytest.mark.parametrize("words", WORDS, ids=" ".join)
def test_an_unknown_option_is_one_line_and_exit_2(words, tmp_path, capsys, monkeypatch):
    """A command line the parser cannot read is a refusal like the others (not a usage block
    and a SystemExit)."""
    monkeypatch.chdir(tmp_path)
    assert main(argv_of(words, tmp_path, "--no-such-option")) == 2
    err = refused(capsys)
    assert "unrecognized arguments: --no-such-option" in err and "--help" in err
    assert os.listdir(tmp_path) == []
