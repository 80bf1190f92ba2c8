"""The package outside a checkout: the reference drives ship inside it (package data,
``micropump_env.reference_drives``) and agree with the run folders that found them, and a
wheel built from the working tree, installed into a fresh virtual environment, scores a run
with ``micropump leaderboard`` from a folder that is not the checkout."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
from pathlib import Path

import pytest

from agents import leaderboard as lb
from agents.policy_files import write_statistics
from micropump_env.reference_drives import REFERENCE_DRIVES, record_of, reference_drive
from solvers.io import sha256_file

REPO = Path(__file__).resolve().parents[1]
# what a wheel is built from (the rest of the checkout is not in it)
SOURCES = ("pyproject.toml", "README.md", "micropump_env", "solvers", "agents")
BUILD_TIMEOUT_S = 300  # generous on a loaded 2-core machine; a quiet run takes about 30 s


def test_shipped_drives_are_the_recorded_ones():
    """Each drive the package ships is byte for byte its run folder's best.json (the gradient
    searches' too) or actions.json (the open-loop optima's), so the two cannot drift, and
    every drive the leaderboard and the task pages read is a shipped one."""
    for name in REFERENCE_DRIVES:
        shipped = Path(reference_drive(name))
        assert shipped.read_bytes() == (REPO / record_of(name)).read_bytes(), name
    used = {t[k] for t in lb.TASKS.values() for k in ("cmaes_drive", *lb.SEARCH_REFERENCES)}
    assert used | set(lb.VARIANT_DRIVES.values()) <= set(REFERENCE_DRIVES)
    assert record_of("wave-K3_caseV_lbfgs") == "results/gradient/wave-K3_caseV_lbfgs/best.json"
    for task in lb.TASKS:
        assert Path(lb.cmaes_drive(task)).is_relative_to(REPO / "micropump_env")
        for name in lb.SEARCH_REFERENCES:
            assert Path(lb.search_file(task, name)).is_relative_to(REPO / "micropump_env")
    with pytest.raises(ValueError, match="not shipped with the package"):
        reference_drive("wave-K3_caseIII_400ev")


def _untrained_run(folder: Path, seed: int, steps: int) -> Path:
    """A real SB3 training folder (an untrained PPO and its statistics, the record training
    writes) on the case-II leaderboard task, as tests/test_leaderboard.py builds them."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import micropump_env

    kwargs = {"case": "II", "randomize": micropump_env.RANDOMIZED}
    folder.mkdir()
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("PeristalticPump-v1", **kwargs)]))
    model = PPO("MlpPolicy", venv, n_steps=64, seed=seed)
    model.num_timesteps = steps  # the leaderboard checks steps_done against the model's
    model.save(folder / "model.zip")
    venv.save(str(folder / "vecnormalize.pkl"))
    write_statistics(venv, str(folder / "vecnormalize.json"))
    venv.close()
    names = ("model.zip", "vecnormalize.pkl", "vecnormalize.json")
    (folder / "meta.json").write_text(json.dumps({
        "algo": "ppo", "env_id": "PeristalticPump-v1", "env_kwargs": kwargs, "seed": seed,
        "steps_done": steps, "steps": steps, "hyperparams": {"policy": "MlpPolicy"},
        "saved": {"files": {n: sha256_file(str(folder / n)) for n in names}}}))
    return folder


def _run(cmd: list, cwd: Path, env: dict, timeout: float = BUILD_TIMEOUT_S) -> str:
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=timeout)
    assert res.returncode == 0, f"{cmd}: exit {res.returncode}\n{res.stdout}\n{res.stderr}"
    return res.stdout


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_scores_a_run(tmp_path):
    pytest.importorskip("stable_baselines3")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PIP_NO_INDEX"] = "1"  # offline: nothing is downloaded
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    # the wheel, built from a copy of the working tree (a build writes build/ and egg-info
    # into its source folder: not into the checkout), with the installed setuptools
    src = tmp_path / "src"
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns(
                "__pycache__", "*.egg-info"))
        else:
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, src / name)
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
          "-w", dist, src], tmp_path, env)
    (wheel,) = dist.glob("micropump_env-*.whl")
    # a fresh venv whose dependencies are this environment's: this interpreter is itself a
    # venv (--system-site-packages would give the base interpreter's packages), so a .pth
    # file appends its site-packages as plain paths, whose .pth files (the checkout's
    # editable install among them) are not run: micropump_env comes from the wheel only
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path, env)
    py = venv / "bin" / "python"
    purelib = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                        tmp_path, env).strip())
    ours = {sysconfig.get_paths()[k] for k in ("purelib", "platlib")}
    (purelib / "_parent_env.pth").write_text("".join(f"{p}\n" for p in sorted(ours)))
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", wheel],
         tmp_path, env)
    assert (venv / "bin" / "micropump").is_file()
    elsewhere = tmp_path / "elsewhere"  # no checkout around
    elsewhere.mkdir()
    _untrained_run(elsewhere / "ppo_s0", 0, 128)
    # `micropump leaderboard` of the installed package, with the tiny protocol of
    # tests/test_leaderboard.py (the command has no protocol options; tests swap the class)
    script = textwrap.dedent(f"""
        import json, sys
        import agents.leaderboard as lb
        import micropump_env
        from micropump_env.cli import main

        assert "{REPO}" not in micropump_env.__file__, micropump_env.__file__
        tiny = lb.Protocol(episodes=2, horizon=2, bootstrap=200, budgets=(128,), min_seeds=2)
        lb.Protocol = lambda *args, **kwargs: tiny
        for task in lb.TASKS:
            print("drive", task, lb.cmaes_drive(task))
        sys.exit(main(["leaderboard", "ppo_s*", "--out", "board", "--json"]))
    """)
    out = _run([py, "-c", script], elsewhere, env)
    drives = [line.split()[-1] for line in out.splitlines() if line.startswith("drive ")]
    assert drives and all(d.startswith(str(venv)) for d in drives)
    table = json.loads((elsewhere / "board" / "leaderboard.json").read_text())
    meta = json.loads((elsewhere / "ppo_s0" / "meta.json").read_text())
    task = table["tasks"][lb.task_of(meta["env_id"], meta["env_kwargs"])]
    assert task["references"]["cmaes"]["normalized"] == pytest.approx(1.0)
    # the search references from the wheel's copies, with their searches' steps
    assert all(task["references"][n]["interaction"]["env_steps"] > 0
               for n in lb.SEARCH_REFERENCES)
    (entry,) = task["entries"]
    assert entry["seeds"] == [0] and entry["budget"] == 128
    assert isinstance(entry["iqm"], float)
    # the console script the wheel installs runs outside the checkout too
    assert "leaderboard" in _run([venv / "bin" / "micropump", "leaderboard", "--help"],
                                 elsewhere, env)
