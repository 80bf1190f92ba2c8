"""The usage examples run as scripts (their ``__main__``, with a command line; tiny
budgets): plain SB3 on the batched vector env, loading an SB3 model and an RLlib checkpoint
with the libraries' own calls; and the vector env made through Gymnasium's usual routes."""

import json
import os
import runpy
import sys

import gymnasium as gym
import numpy as np
import pytest

import micropump_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED_RLLIB = os.path.join(ROOT, "results", "rl", "rllib-ppo_caseII_98k_s0")


def _run(script: str, *args: str, cwd, capsys, monkeypatch) -> dict:
    """The JSON line ``python examples/SCRIPT ARGS`` prints, run in ``cwd`` (in this process:
    the imports are shared)."""
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [script, *args])
    capsys.readouterr()
    runpy.run_path(os.path.join(ROOT, "examples", script), run_name="__main__")
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_plain_sb3_on_the_batched_env_then_loaded_with_sb3(tmp_path, capsys, monkeypatch):
    model = tmp_path / "ppo"
    res = _run("sb3_batched.py", "--out", str(model), "--steps", "128", "--n-envs", "2",
               cwd=tmp_path, capsys=capsys, monkeypatch=monkeypatch)
    assert res["steps"] == 128 and (model / "model.zip").is_file()
    played = _run("load_sb3_model.py", str(model), cwd=tmp_path, capsys=capsys,
                  monkeypatch=monkeypatch)
    assert np.isfinite(played["return"]) and played["paper_drive_return"] > 1.0


@pytest.mark.skipif(not os.path.isdir(SHIPPED_RLLIB), reason="the shipped RLlib run")
def test_shipped_rllib_checkpoint_loads_with_plain_rllib(tmp_path, capsys, monkeypatch):
    pytest.importorskip("ray")
    # trained on the v0 id (its meta.json): played on it, which warns that it is deprecated
    with pytest.warns(micropump_env.DeprecatedTaskWarning, match="PeristalticPump-v0 is dep"):
        played = _run("load_rllib_checkpoint.py", SHIPPED_RLLIB, cwd=tmp_path, capsys=capsys,
                      monkeypatch=monkeypatch)
    assert played["over_paper_drive"] > 1.5  # the shipped policy pumps about 2.1x the wave


def test_vector_env_options_through_gymnasium():
    # the native vector env takes its options as make_vec's keyword arguments (Gymnasium
    # refuses vector_kwargs for vector entry points); the sync route takes vector_kwargs
    native = gym.make_vec("PeristalticPump-v1", num_envs=2, autoreset_mode="SameStep")
    assert native.metadata["autoreset_mode"].value == "SameStep"
    sync = gym.make_vec("PeristalticPump-v1", num_envs=2, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": "SameStep"})
    assert sync.metadata["autoreset_mode"].value == "SameStep"
    a = np.full((2, 6), 0.3, dtype=np.float32)
    o1, _ = native.reset(seed=5)
    o2, _ = sync.reset(seed=5)
    np.testing.assert_allclose(native.step(a)[0], sync.step(a)[0], rtol=0, atol=1e-6)
    native.close()
    sync.close()


def test_search_convergence_figure_from_two_logs(tmp_path, monkeypatch):
    cm, gr = tmp_path / "cmaes", tmp_path / "grad"
    cm.mkdir()
    gr.mkdir()
    (cm / "log.json").write_text(json.dumps([{"score": 0.3}, {"score": 0.9}, {"score": 0.5}]))
    (gr / "log.json").write_text(json.dumps([{"Q_over_a3omega": 0.8},
                                             {"Q_over_a3omega": float("nan")},
                                             {"Q_over_a3omega": 1.2}]))
    out = tmp_path / "fig.png"
    monkeypatch.setattr(sys, "argv", ["search_convergence.py", str(cm), str(gr), "--out",
                                      str(out)])
    runpy.run_path(os.path.join(ROOT, "examples", "search_convergence.py"), run_name="__main__")
    assert out.stat().st_size > 10_000
    mod = runpy.run_path(os.path.join(ROOT, "examples", "search_convergence.py"))
    assert list(mod["best_so_far"](str(gr))[1]) == [0.8, 0.8, 1.2]
