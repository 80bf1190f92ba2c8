"""Hostile run folders on the leaderboard's submission paths (issue 31 item 1; the hostile
probe of 886340d): no code of a handed-in folder, of a folder beside one or of the current
directory is imported, whatever the grant; a folder whose meta.json, learning curve or
weights are not what they say is one refusal (or one run without a curve), never a crash of
the whole board; numbers that would place or show a run wrongly are refused.

Every folder is built here, tiny, in tmp_path: nothing is trained. The table tests use the
small protocol of tests/test_leaderboard_agents.py (2 episodes of 2 control intervals)."""

import contextlib
import importlib
import io
import json
import os
import sys
import zipfile

import numpy as np
import pytest

import micropump_env  # noqa: F401  (registers the ids)
from agents import leaderboard as lb
from agents import leaderboard_figures as figs
from agents.policy_files import MAX_SHOWN_CHARS, read_npz
from agents.submissions import (
    load_callable,
    read_weights,
    resolve_callable,
    save_callable_run,
    unrecorded_weights,
)

TINY = {"episodes": 2, "horizon": 2, "bootstrap": 200, "min_seeds": 2}
CASE_II = next(t for t, v in lb.TASKS.items() if v["title"].startswith("case II"))
OBS, ACT = 39, 6
MLP = "agents.submissions:mlp_policy"  # the project's callable: needs no grant
# a module that leaves a marker when it is imported (its code ran)
MARKER_MODULE = '''
import pathlib
pathlib.Path({marker!r}).touch()


def make(weights, observation_space, action_space):
    return lambda obs: obs[:6]
'''


def _write_module(path, marker) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(MARKER_MODULE.format(marker=str(marker)))
    importlib.invalidate_caches()  # (the finders cache directory listings)


def _callable_run(folder, callable_name: str = MLP, seed: int = 0, **meta) -> str:
    """A callable run folder of the case-II task (an MLP's weights for the project's
    callable), with ``meta`` changed in its meta.json."""
    rng = np.random.default_rng(seed)
    layers = {"0.weight": rng.normal(0, 0.1, (8, OBS)), "0.bias": np.zeros(8),
              "2.weight": rng.normal(0, 0.1, (ACT, 8)), "2.bias": np.zeros(ACT)}
    save_callable_run(str(folder), callable_name, CASE_II, seed=seed, steps_done=100,
                      weights=layers, algo="mlp-test")
    if meta:
        _edit_meta(folder, **meta)
    return str(folder)


def _edit_meta(folder, **changes) -> None:
    path = os.path.join(folder, "meta.json")
    with open(path) as f:
        meta = json.load(f)
    with open(path, "w") as f:
        json.dump({**meta, **changes}, f)


def _spaces():
    import gymnasium as gym

    return (gym.spaces.Box(-np.inf, np.inf, (OBS,)), gym.spaces.Box(-1.0, 1.0, (ACT,)))


@pytest.fixture
def clean_modules():
    """Names this test may make importable: forgotten afterwards (sys.modules)."""
    names: list[str] = []
    yield names
    for name in list(sys.modules):
        if name.split(".")[0] in names:
            sys.modules.pop(name, None)


# -- A: which code is imported ------------------------------------------------------------
def test_a_package_in_a_handed_in_folder_runs_nothing_granted_or_not(tmp_path, monkeypatch,
                                                                     clean_modules):
    """The probe's A1: ``mp_subs.evil_s0.pol`` where ``mp_subs/evil_s0`` is the handed-in run
    and ``mp_subs``'s folder is on sys.path (python -m from there puts it first): locating
    the module imported its parents, running the run's own __init__.py. Every part is now
    located without importing, and the refusal offers no grant for such a name."""
    marker = tmp_path / "CODE_RAN"
    run = tmp_path / "proj" / "mp_subs" / "evil_s0"
    name = "mp_subs.evil_s0.pol:make"
    _callable_run(run, name)
    _write_module(run / "__init__.py", marker)
    _write_module(run / "pol.py", marker)
    monkeypatch.syspath_prepend(str(tmp_path / "proj"))
    clean_modules.append("mp_subs")
    for granted in ((name,), ()):
        with pytest.raises(ValueError, match="in the handed-in folder") as err:
            resolve_callable(name, granted, (str(run),))
        assert "--callable" not in str(err.value)  # no grant offered for it
    e = lb.inspect_run(str(run), lb.Protocol(**TINY), (name,), untrusted=(str(run),))
    assert "in the handed-in folder" in e["skipped"]
    assert not marker.exists()
    assert "mp_subs.evil_s0" not in sys.modules


def test_a_module_beside_a_handed_in_folder_is_not_imported(tmp_path, monkeypatch,
                                                            clean_modules):
    """The probe's A2: ``helper.py`` beside the handed-in ``run_s0`` (python -m from their
    folder makes it importable) is refused, granted; the same module elsewhere is not."""
    marker = tmp_path / "CODE_RAN"
    sub = tmp_path / "sub"
    run = _callable_run(sub / "run_s0", "mp_beside_helper:make")
    _write_module(sub / "mp_beside_helper.py", marker)
    monkeypatch.syspath_prepend(str(sub))
    clean_modules.append("mp_beside_helper")
    grant = ("mp_beside_helper:make",)
    with pytest.raises(ValueError, match=r"beside the handed-in folder .*run_s0"):
        resolve_callable("mp_beside_helper:make", grant, (run,))
    e = lb.inspect_run(run, lb.Protocol(**TINY), grant)
    assert "beside the handed-in folder" in e["skipped"] and not marker.exists()
    # the run handed in from another folder: the module is the user's own, and is located
    other = _callable_run(tmp_path / "elsewhere" / "run_s0", "mp_beside_helper:make")
    assert resolve_callable("mp_beside_helper:make", grant, (other,)).origin == \
        str(sub / "mp_beside_helper.py")
    assert not marker.exists()  # located, not imported


def test_a_module_of_the_current_directory_is_not_imported(tmp_path, monkeypatch,
                                                           clean_modules):
    """The current directory is on sys.path under python -m, but it is not the installed
    environment: a callable found there is refused (granted), and offered no grant."""
    marker = tmp_path / "CODE_RAN"
    work = tmp_path / "work"
    _write_module(work / "mp_cwd_policy.py", marker)
    run = _callable_run(tmp_path / "runs" / "r_s0", "mp_cwd_policy:make")
    monkeypatch.syspath_prepend(str(work))
    clean_modules.append("mp_cwd_policy")
    monkeypatch.chdir(work)
    for granted in (("mp_cwd_policy:make",), ()):
        with pytest.raises(ValueError, match="in the current directory") as err:
            resolve_callable("mp_cwd_policy:make", granted, (run,))
        assert "--callable" not in str(err.value)
    monkeypatch.chdir(tmp_path)  # the same folder on sys.path, not the current directory
    assert resolve_callable("mp_cwd_policy:make", ("mp_cwd_policy:make",), (run,))
    assert not marker.exists()


def test_a_granted_callable_that_exits_is_a_refusal_of_its_run(tmp_path, monkeypatch,
                                                               clean_modules):
    """SystemExit from a granted callable (B7) refused its run instead of ending the board
    with no table; a KeyboardInterrupt still ends it."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "mp_exiting.py").write_text(
        "import sys\n\n\ndef make(weights, observation_space, action_space):\n"
        "    sys.exit(0)\n\n\ndef interrupted(weights, observation_space, action_space):\n"
        "    raise KeyboardInterrupt\n")
    importlib.invalidate_caches()
    monkeypatch.syspath_prepend(str(site))
    clean_modules.append("mp_exiting")
    run = _callable_run(tmp_path / "runs" / "exit_s0", "mp_exiting:make")
    meta = json.loads((tmp_path / "runs" / "exit_s0" / "meta.json").read_text())
    resolved = resolve_callable("mp_exiting:make", ("mp_exiting:make",), (run,))
    with pytest.raises(ValueError, match="callable mp_exiting:make: SystemExit: 0"):
        load_callable(run, meta, resolved, *_spaces(), 1)
    resolved = resolve_callable("mp_exiting:interrupted", ("mp_exiting:interrupted",), (run,))
    with pytest.raises(KeyboardInterrupt):
        load_callable(run, meta, resolved, *_spaces(), 1)


# -- B: what crashed the board ------------------------------------------------------------
def _npz_claiming(path, shape, name: str = "W") -> None:
    """An .npz of one member whose .npy header claims ``shape`` and holds 16 bytes."""
    from numpy.lib import format as npy

    buf = io.BytesIO()
    npy.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(f"{name}.npy", buf.getvalue() + b"\0" * 16)


def test_an_npz_header_claiming_more_than_its_member_holds_is_refused_unallocated(tmp_path):
    """B5: numpy allocates an array by its header's shape; a member of 16 bytes claiming
    10**13 elements (80 TB) is refused before anything is allocated, as weights and as an
    SB3 learning curve; an honest archive reads as np.load does."""
    _npz_claiming(tmp_path / "bomb.npz", (10**13,))
    with pytest.raises(ValueError, match=r"header claims shape \(10000000000000,\)"):
        read_weights((tmp_path / "bomb.npz").read_bytes(), "bomb.npz")
    run = tmp_path / "sac_s0"
    (run / "eval").mkdir(parents=True)
    _npz_claiming(run / "eval" / "evaluations.npz", (10**13,), "timesteps")
    curve = figs.learning_curve(str(run), {}, "sb3")
    assert curve["source"] is None and "header claims" in curve["why"]
    a = {"W": np.arange(12.0).reshape(3, 4), "n": np.arange(3, dtype=np.int32)}
    np.savez_compressed(tmp_path / "ok.npz", **a)
    got = read_npz((tmp_path / "ok.npz").read_bytes(), "ok.npz", "biuf")
    assert set(got) == {"W", "n"} and all(np.array_equal(got[k], a[k]) for k in a)
    assert got["n"].dtype == np.int32 and not got["W"].flags.writeable


@pytest.mark.parametrize("history, words", [
    ([{"env_steps": {}, "mean_return": 1.0}], "steps {}: not a finite number"),
    ([{"env_steps": 10**400, "mean_return": 1.0}], "(401 characters): not a finite number"),
    ([{"env_steps": 1, "mean_return": [1, 2]}], "returns [1, 2]: not a finite number")],
    ids=["dict", "huge-int", "list"])
def test_history_numbers_that_are_not_floats_leave_the_run_without_a_curve(history, words):
    """B4: a learning curve's numbers a dict, a list or an integer of 400 digits made a
    TypeError or OverflowError after every evaluation; now that run has no curve."""
    curve = figs.learning_curve("unused", {"history": history}, "callable")
    assert curve["source"] is None and words in curve["why"]


def test_an_rllib_progress_line_of_a_huge_integer_is_left_out(tmp_path):
    (tmp_path / "progress.jsonl").write_text(
        '{"env_steps": 10, "episode_return_mean": 0.5}\n'
        '{"env_steps": 1' + "0" * 400 + ', "episode_return_mean": 1}\n'
        '{"env_steps": 20, "episode_return_mean": 0.7}\n')
    curve = figs.learning_curve(str(tmp_path), {}, "rllib")
    assert curve["env_steps"] == [10, 20] and curve["returns"] == [0.5, 0.7]


def test_an_eval_folder_linked_to_another_run_or_steps_not_real_give_no_curve(tmp_path):
    """C11: eval/ a link to another run's eval/ showed that run's curve; timesteps of dates
    or complex numbers were taken as steps."""
    other = tmp_path / "other_s0"
    (other / "eval").mkdir(parents=True)
    np.savez(other / "eval" / "evaluations.npz", timesteps=np.array([64, 128]),
             results=np.array([[1.0], [2.0]]))
    assert figs.learning_curve(str(other), {}, "sb3")["returns"] == [1.0, 2.0]
    linked = tmp_path / "linked_s0"
    linked.mkdir()
    os.symlink(other / "eval", linked / "eval")
    curve = figs.learning_curve(str(linked), {}, "sb3")
    assert curve["source"] is None and "is a symbolic link" in curve["why"]
    for steps, dtype in ((np.array(["2020-01-01"], dtype="datetime64[D]"), "datetime64"),
                         (np.array([1j]), "complex128")):
        np.savez(other / "eval" / "evaluations.npz", timesteps=steps, results=np.zeros((1, 2)))
        curve = figs.learning_curve(str(other), {}, "sb3")
        assert curve["source"] is None and f"of dtype {dtype}" in curve["why"]


@pytest.mark.parametrize("changes, words", [
    ({"env_kwargs": [1]}, "meta.json env_kwargs=[1]: must be a JSON object"),
    ({"env_kwargs": "abc"}, "meta.json env_kwargs='abc': must be a JSON object"),
    ({"env_kwargs": 5}, "meta.json env_kwargs=5: must be a JSON object"),
    ({"env_id": 5}, "meta.json is not that of a run"),
    ({"hyperparams": {"algo_kwargs": [1]}}, "hyperparams algo_kwargs=[1]: must be a JSON"),
    ({"hyperparams": {"algo_kwargs": {"use_sde": True}, "policy_kwargs": [2]}},
     "hyperparams policy_kwargs=[2]: must be a JSON object"),
    ({"hyperparams": {"algo_kwargs": {"use_sde": True}, "policy_kwargs": {
        "log_std_init": "x"}}}, "log_std_init='x': must be a finite number"),
    ({"wall_s": 10**400}, None)],
    ids=["kw-list", "kw-str", "kw-int", "env-id-int", "algo-kwargs-list", "policy-kwargs-list",
         "log-std-str", "wall-huge"])
def test_a_meta_json_of_the_wrong_types_is_one_refusal(tmp_path, changes, words):
    """B3, B6, D12: values of the wrong JSON type made a TypeError, AttributeError or a
    format error (or refused the whole board); each is now the reason of its run."""
    run = _callable_run(tmp_path / "r_s0", **changes)
    e = lb.inspect_run(run, lb.Protocol(**TINY))
    if words is None:  # not a number of seconds: no wall time, the run scored
        assert "skipped" not in e and e["interaction"]["wall_s"] is None
    else:
        assert words in e["skipped"] and "\n" not in e["skipped"]


@pytest.mark.parametrize("kind", ["fifo", "devzero", "folder"])
def test_a_meta_json_that_is_not_a_file_is_one_refusal(tmp_path, kind):
    run = tmp_path / "r_s0"
    run.mkdir()
    meta = run / "meta.json"
    {"fifo": lambda: os.mkfifo(meta), "devzero": lambda: os.symlink("/dev/zero", meta),
     "folder": lambda: meta.mkdir()}[kind]()
    e = lb.inspect_run(str(run), lb.Protocol(**TINY))
    assert "no readable meta.json" in e["skipped"] and "not a regular file" in e["skipped"]
    with pytest.raises(ValueError, match="not a folder"):  # a path that is no folder at all
        lb.inspect_run(str(tmp_path / "absent"), lb.Protocol(**TINY))


# -- C: numbers that placed or showed a run wrongly ---------------------------------------
class _PumpSpaces:
    """The smallest env an SB3 model is made with: the pump's spaces, never stepped."""

    def __init__(self) -> None:
        import gymnasium as gym

        class Env(gym.Env):
            observation_space, action_space = _spaces()

            def reset(self, *, seed=None, options=None):
                return np.zeros(OBS, np.float32), {}

            def step(self, action):
                return np.zeros(OBS, np.float32), 0.0, False, False, {}

        self.env = Env()


def test_sb3_steps_are_the_steps_of_its_model(tmp_path):
    """C8: a model.zip of 4,096 steps whose meta.json says 0 was placed at the smallest
    budget by meta.json alone; the steps are now checked against num_timesteps in the
    model's data."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from agents.submissions import save_sb3_run

    model = PPO("MlpPolicy", _PumpSpaces().env, n_steps=64, seed=3, device="cpu")
    model.num_timesteps = 4096  # as a training of 4,096 steps leaves it
    run = tmp_path / "ppo_s3"
    save_sb3_run(model, str(run), CASE_II)
    e = lb.inspect_run(str(run), lb.Protocol(**TINY))
    assert "skipped" not in e and e["budget"] == 4096 and e["steps"] == 4096
    for claimed in (0, 4095, 4097):
        _edit_meta(run, steps_done=claimed, steps=claimed)
        e = lb.inspect_run(str(run), lb.Protocol(**TINY))
        assert f"meta.json says steps_done {claimed} but its model.zip was trained for " \
               "4,096 steps" in e["skipped"]


def test_runs_of_one_folder_name_have_their_own_names():
    """C9: the names of runs on the table, their stored evaluations and learning curves."""
    assert lb.run_names(["a/x/s0", "b/y/s0", "c/s1"]) == ["x/s0", "y/s0", "s1"]
    assert lb.run_names(["p/x/s0", "q/x/s0/"]) == ["p/x/s0", "q/x/s0"]
    assert lb.run_names(["runs/s0", "runs/s0"]) == ["s0", "s0"]  # one folder twice


def _apg_run(folder, seed: int = 0, hidden=(8,), saved: bool = True, **meta) -> str:
    """An APG run folder as `micropump train apg` writes it (policy.pt of a fresh policy of
    ``hidden``, meta.json with ``saved.files`` when ``saved``), nothing trained."""
    import torch

    from agents.apg import POLICY_FORMAT, make_policy
    from solvers.io import sha256_file

    os.makedirs(folder)
    policy = make_policy(OBS, ACT, list(hidden), False, seed=seed)
    run_id = f"{seed:032d}"
    torch.save({"format": POLICY_FORMAT, "policy_config": policy.config(),
                "policy_dtype": "float64", "policy": policy.state_dict(), "env_id": CASE_II,
                "env_kwargs": {}, "episode_steps": 2, "steps": 4, "run_id": run_id},
               os.path.join(folder, "policy.pt"))
    record = {"algo": "apg", "env_id": CASE_II, "env_kwargs": {}, "seed": seed,
              "steps_done": 4, "steps": 4, "run_id": run_id, "hidden": list(hidden),
              "dtype": "float64", **meta}
    if saved:
        record["saved"] = {"run_id": run_id, "steps": 4, "files": {
            "policy.pt": sha256_file(os.path.join(folder, "policy.pt"))}}
    with open(os.path.join(folder, "meta.json"), "w") as f:
        json.dump(record, f)
    return str(folder)


def test_apg_weights_are_checked_against_their_record_where_there_is_one(tmp_path):
    """C10: policy.pt with edited weights was scored with no warning; a run that records the
    SHA-256 of policy.pt is checked against it (a record without it is refused), and a run
    from before the record is scored with a note saying its weights have no record."""
    import torch

    p = lb.Protocol(**TINY)
    run = _apg_run(tmp_path / "apg_s0")
    e = lb.inspect_run(run, p)
    assert "skipped" not in e and e["note"] is None
    rec = torch.load(os.path.join(run, "policy.pt"), weights_only=True)
    rec["policy"] = {k: v * 0 for k, v in rec["policy"].items()}  # the weights edited
    torch.save(rec, os.path.join(run, "policy.pt"))
    assert "its SHA-256 differs from the one" in lb.inspect_run(run, p)["skipped"]
    _edit_meta(run, saved={"files": {}})
    assert "lists no SHA-256 of policy.pt" in lb.inspect_run(run, p)["skipped"]
    old = _apg_run(tmp_path / "apg_old_s1", seed=1, saved=False)
    e = lb.inspect_run(old, p)
    assert "skipped" not in e and e["note"].startswith("no record of its weights")
    assert e["note"] == unrecorded_weights(json.loads(open(os.path.join(old, "meta.json"))
                                                      .read()), "apg")


def test_a_huge_value_in_a_refusal_is_cut_to_one_short_line(tmp_path):
    """D14: a policy config of 3,000 layers (in policy.pt; the policy is not built) made a
    refusal of 18 kB."""
    import torch

    run = _apg_run(tmp_path / "apg_s0", saved=False)
    rec = torch.load(os.path.join(run, "policy.pt"), weights_only=True)
    rec["policy_config"]["hidden"] = [4096] * 3000
    torch.save(rec, os.path.join(run, "policy.pt"))
    with pytest.raises(ValueError, match="over the size of an APG policy") as err:
        lb.run_policy(run, json.loads(open(os.path.join(run, "meta.json")).read()))
    assert "(18000 characters)" in str(err.value)
    assert len(str(err.value)) < MAX_SHOWN_CHARS + 200


# -- D: the board as a whole --------------------------------------------------------------
@pytest.fixture
def tiny_protocol(monkeypatch):
    """`micropump leaderboard` with the small protocol (the command has no protocol options;
    as tests/test_leaderboard_agents.py does)."""
    protocol = lb.Protocol
    monkeypatch.setattr(lb, "Protocol", lambda: protocol(**TINY))


def _cli(args: list[str]) -> tuple[int, str]:
    from micropump_env.cli import main

    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = main(args)
    return rc, err.getvalue()


def test_the_board_goes_on_past_bad_folders_and_runs_of_one_name_keep_their_curves(
        tmp_path, tiny_protocol):
    """D12 and C9 through the command: folders whose meta.json is a FIFO, of an env_id that
    is a number, of env_kwargs a list are one line each on stderr and in ``skipped``; the
    table is written. Two runs named ``s0`` (x/s0, y/s0) are two entries, each with its own
    learning curve and its own stored evaluation; an old APG run is scored with its note."""
    base = tmp_path / "runs"
    x = _callable_run(base / "x" / "s0", seed=0, history=[
        {"env_steps": 50, "mean_return": 0.1}, {"env_steps": 100, "mean_return": 0.2}])
    y = _callable_run(base / "y" / "s0", seed=1, history=[
        {"env_steps": 50, "mean_return": 0.3}, {"env_steps": 100, "mean_return": 0.4}])
    fifo = base / "fifo_s2"
    fifo.mkdir()
    os.mkfifo(fifo / "meta.json")
    env5 = _callable_run(base / "env5_s3", seed=3, env_id=5)
    kwl = _callable_run(base / "kwlist_s4", seed=4, env_kwargs=[1])
    apg = _apg_run(base / "apg_old_s5", seed=5, saved=False)
    out = tmp_path / "board"
    rc, err = _cli(["leaderboard", x, y, str(fifo), env5, kwl, apg, "--out", str(out)])
    assert rc == 0, err
    table = json.loads((out / "leaderboard.json").read_text())
    why = {s["run"]: s["why"] for s in table["skipped"]}
    assert set(why) == {"fifo_s2", "env5_s3", "kwlist_s4"}
    lines = err.splitlines()
    for name in why:
        assert sum(line.startswith(f"not on the table: {name}: ") for line in lines) == 1
    entries = table["tasks"][CASE_II]["entries"]
    curves = {r: c.get("returns") for e in entries for r, c in zip(e["runs"], e["curves"],
                                                                 strict=True)}
    assert curves["x/s0"] == [0.1, 0.2] and curves["y/s0"] == [0.3, 0.4]
    assert {"run_x%2Fs0.json", "run_y%2Fs0.json"} <= set(os.listdir(out / "evaluations"))
    (apg_entry,) = [e for e in entries if e["runs"] == ["apg_old_s5"]]
    assert apg_entry["notes"]["apg_old_s5"].startswith("no record of its weights")
    assert "Scored with a note: `apg_old_s5` (no record of its weights" in \
        (out / "leaderboard.md").read_text()


@pytest.mark.parametrize("kind", ["missing", "no-markers", "link"])
def test_a_page_the_table_cannot_go_into_is_refused_before_any_run_is_played(
        tmp_path, tiny_protocol, kind):
    """D13: a missing page, one without the markers or a symbolic link was refused only once
    every run had been evaluated."""
    run = _callable_run(tmp_path / "runs" / "r_s0")
    page = tmp_path / "page.md"
    good = tmp_path / "good.md"
    good.write_text(f"# Board\n\n{lb.LEADERBOARD_BEGIN}\n{lb.LEADERBOARD_END}\n")
    if kind == "no-markers":
        page.write_text("# Board\n")
    elif kind == "link":
        os.symlink(good, page)
    out = tmp_path / "board"
    rc, err = _cli(["leaderboard", run, "--out", str(out), "--page", str(page)])
    assert rc == 2 and "--page" in err and len(err.strip().splitlines()) == 1, err
    assert not (out / "evaluations").exists()  # nothing played


def test_curves_of_returns_too_large_to_normalize_are_not_drawn_nor_counted():
    """D16: returns of +-1e308 vanished from the figure (an overflow) while the legend said
    the seed was drawn: such a curve is left out of the pairs the legend counts."""
    refs = {"random": {"mean_return": -0.5}, "cmaes": {"mean_return": 0.25}}
    good = {"source": "s", "env_steps": [1, 2], "returns": [0.0, 0.1]}
    huge = {"source": "s", "env_steps": [1, 2], "returns": [1e308, -1e308]}
    drawn = figs.normalized_curves({"curves": [good, huge, {"source": None}]}, refs)
    assert len(drawn) == 1 and drawn[0][1] == pytest.approx([0.5 / 0.75, 0.6 / 0.75])


def test_a_long_figure_title_is_wrapped_to_the_figure():
    """D16: the curves figure of one panel cut its title at both edges."""
    fig = figs._figure(1)
    figs._suptitle(fig, "Learning curves: each run's own record, IQM over seeds with a 95% "
                        "bootstrap band; star: the held-out score")
    fig.canvas.draw()
    box = fig._suptitle.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width
