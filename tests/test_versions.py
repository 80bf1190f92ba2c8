"""Versioned tasks: the v1 ids of the sub-stepping dynamics beside their deprecated v0 ids
(registered, the same environment, a warning that says what changed), a version history for
every id, and the provenance every run records (package version, commit, env spec)."""

import json
import shutil
import subprocess
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import micropump_env
from micropump_env import registration
from micropump_env.provenance import PROVENANCE_KEY, code_version, env_spec_record, run_provenance

ROOT = Path(__file__).resolve().parents[1]
TINY = {"N": 2, "steps_per_period": 32, "P": 306.3}  # tests/conftest.py TINY_ENV_KWARGS
PAIRS = [("PeristalticPump-v0", "PeristalticPump-v1"), ("GearPump-v0", "GearPump-v1")]


def _ids() -> list[str]:
    return [i for i, s in gym.registry.items() if str(s.entry_point).startswith("micropump_env")]


@pytest.mark.parametrize("old, new", PAIRS)
def test_v0_is_registered_beside_v1_as_the_same_environment(old, new):
    a, b = gym.spec(old), gym.spec(new)
    assert (a.entry_point, a.vector_entry_point, a.kwargs, a.max_episode_steps) == \
        (b.entry_point, b.vector_entry_point, b.kwargs, b.max_episode_steps)
    dep = micropump_env.DEPRECATED[old]
    assert dep.replacement == new and dep.same_env


@pytest.mark.parametrize("old, new", PAIRS)
def test_making_a_v0_id_warns_what_changed(old, new):
    kw = {"P": TINY["P"]} if old.startswith("Peristaltic") else {}
    with pytest.warns(micropump_env.DeprecatedTaskWarning) as caught:
        gym.make(old, **kw).close()
    (ours,) = [w for w in caught if w.category is micropump_env.DeprecatedTaskWarning]
    text = str(ours.message)
    assert new in text and "b9ee7d1" in text and "sub-steps" in text and "CFLError" in text
    assert ours.filename == __file__  # attributed to the caller of gym.make
    with pytest.warns(micropump_env.DeprecatedTaskWarning, match=new):
        gym.make_vec(old, num_envs=1, **kw).close()
    with warnings.catch_warnings():  # the current id makes no deprecation warning
        warnings.simplefilter("error", DeprecationWarning)
        gym.make(new, **kw).close()
        gym.make_vec(new, num_envs=1, **kw).close()


def test_v0_and_v1_play_the_same_episode():
    actions = np.random.default_rng(0).uniform(-1, 1, (6, 6)).astype(np.float32)
    out = []
    for env_id in ("PeristalticPump-v0", "PeristalticPump-v1"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            env = gym.make(env_id, **TINY)
        env.reset(seed=2)
        out.append([env.step(a)[1] for a in actions])
        env.close()
    assert out[0] == out[1]


def test_every_id_has_its_version_history():
    ids = _ids()
    assert set(ids) == {i for i, *_ in registration.registered_envs()}
    for env_id in ids:
        history = registration.history(env_id)
        version = env_id.rsplit("-v", 1)[1]
        versions = [c.version for c in history]
        assert versions[0] == "v0" and f"v{version}" in versions, env_id
        # the history of a name reaches its newest registered version
        newest = max(int(i.rsplit("-v", 1)[1]) for i in ids
                     if registration.family(i) == registration.family(env_id))
        assert versions[-1] == f"v{newest}", env_id
        assert all(c.date.startswith("2026-") and c.text for c in history)
    # the dynamics change is on the pumps' history, where their v0 changed in place
    for name in ("PeristalticPump", "GearPump"):
        assert any(c.commit == "b9ee7d1" and "changed in place" in c.text
                   for c in registration.HISTORY[name])


def test_case_iv_is_deprecated_and_off_the_ladder():
    assert registration.CASE_IV_ID in gym.registry
    assert registration.CASE_IV_ID not in micropump_env.VARIANTS
    dep = micropump_env.DEPRECATED[registration.CASE_IV_ID]
    assert dep.replacement == "PeristalticPumpCaseV-v0" and not dep.same_env


def test_a_v1_run_and_a_v0_run_of_the_same_arguments_are_one_leaderboard_task():
    """The leaderboard matches runs to tasks by entry point and arguments: the v0 and v1 ids
    make the same environment, so their runs compete in one row."""
    from agents.leaderboard import task_of

    kw = {"case": "II", "randomize": micropump_env.RANDOMIZED}
    assert task_of("PeristalticPump-v1", kw) == task_of("PeristalticPump-v0", kw) \
        == task_of("PeristalticPumpRandomized-v0", None) is not None


def test_provenance_records_the_code_and_the_env_spec():
    p = run_provenance("PeristalticPump-v1", {"case": "V"})
    assert p["package"] == "micropump-env" and p["version"] == micropump_env.__version__
    spec = gym.envs.registration.EnvSpec.from_json(json.dumps(p["env_spec"]))
    assert spec.id == "PeristalticPump-v1" and spec.kwargs["case"] == "V"
    assert spec.kwargs["preset"] == "reduced"  # the registered defaults under the run's
    git = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                         text=True) if shutil.which("git") and (ROOT / ".git").exists() else None
    if git is not None and git.returncode == 0:  # a checkout git can read
        assert p["commit"] == git.stdout.strip() and isinstance(p["dirty"], bool)
    assert run_provenance() == code_version()  # no env: the code only
    with pytest.raises(ValueError, match="env_id='Nope-v0'"):
        env_spec_record("Nope-v0")
    # a record never stops the run that writes it
    assert run_provenance("Nope-v0", {"a": 1})["env_spec"] == {
        "id": "Nope-v0", "registered": False, "kwargs": {"a": 1}}


def test_a_training_records_its_provenance(tiny_ppo_run):
    meta = json.loads((Path(tiny_ppo_run) / "meta.json").read_text())
    p = meta[PROVENANCE_KEY]
    assert p["env_spec"]["id"] == meta["env_id"]
    assert p["env_spec"]["kwargs"]["N"] == meta["env_kwargs"]["N"]
    assert {"version", "commit", "dirty"} <= set(p)


def test_a_search_records_its_provenance(tmp_path):
    from agents.cmaes import CMAESRun
    from agents.evaluators import SerialEvaluator

    def sphere(x):
        return {"Q_over_a3omega": -float(np.sum(np.asarray(x) ** 2))}

    run = CMAESRun(sphere, np.zeros(2), 0.3, (-np.ones(2), np.ones(2)), 8, str(tmp_path),
                   seed=1, config={"env": "PeristalticPump-v1"})
    result = run.run(SerialEvaluator(), progress=False)
    best = json.loads((tmp_path / "best.json").read_text())
    assert best[PROVENANCE_KEY]["env_spec"]["id"] == "PeristalticPump-v1"
    assert result[PROVENANCE_KEY] == best[PROVENANCE_KEY]


def test_records_written_before_provenance_still_load():
    """A shipped leaderboard run's meta.json from before provenance existed (trained on the v0
    id, sub-stepping) loads as before and is still matched to its task."""
    from agents.leaderboard import Protocol, inspect_run, read_run, task_of

    runs = sorted((ROOT / "results" / "runs").glob("lb32k_caseV_sac_s*"))
    assert runs, "the shipped leaderboard runs"
    meta = read_run(str(runs[0]))
    assert PROVENANCE_KEY not in meta and meta["env_id"] == "PeristalticPump-v0"
    # the leaderboard reads a v0 run under the current id (and plays its task's id): it makes
    # no deprecated id, not even Gymnasium's "out of date" lookup
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        assert task_of(meta["env_id"], meta["env_kwargs"]) == \
            "PeristalticPumpRandomizedCaseV-v0"
        inspected = inspect_run(str(runs[0]), Protocol())
    assert "skipped" not in inspected and inspected["budget"] == 32768


def test_nothing_defaults_to_a_deprecated_id():
    """Nothing in the project makes a deprecated id unless asked: the ``--env`` default of
    every subcommand, and the default of every ``env_id`` parameter of the agents' public
    functions and classes, is a current id (PeristalticPump-v1, ...)."""
    import importlib
    import inspect
    import pkgutil

    import agents
    from micropump_env.cli import commands

    found = {}
    for words, leaf in commands().items():
        for action in leaf.options:
            if "--env" in action.option_strings:
                found["micropump " + " ".join(words)] = action.default
    assert {"micropump train ppo", "micropump train apg", "micropump sweep"} <= set(found)
    for info in pkgutil.iter_modules(agents.__path__):
        mod = importlib.import_module(f"agents.{info.name}")
        for name in getattr(mod, "__all__", ()):
            obj = getattr(mod, name)
            if not callable(obj):
                continue
            try:
                params = inspect.signature(obj).parameters
            except (TypeError, ValueError):  # a builtin or an object without a signature
                continue
            if "env_id" in params and isinstance(params["env_id"].default, str):
                found[f"agents.{info.name}.{name}"] = params["env_id"].default
    assert {"agents.apg.train_apg", "agents.evaluators.DriveObjective"} <= set(found)
    registered = set(_ids())
    for where, env_id in found.items():
        assert env_id in registered and env_id not in micropump_env.DEPRECATED, (where, env_id)


def test_package_version_is_pyprojects():
    """The version every run records is the one the wheel is built with."""
    import tomllib
    from pathlib import Path

    import micropump_env

    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    with open(pyproject, "rb") as f:
        assert tomllib.load(f)["project"]["version"] == micropump_env.__version__
