"""The policy trained through the simulator (``agents.apg``): the differentiable observation
is the env's, the gradient of a BPTT window's loss in a policy parameter agrees with a central
difference, the graph is cut without changing the state, a few updates raise the return, a
run writes its folder and a loadable policy, and a resumed run ends in the state of an
uninterrupted one. Tiny problems: case V with 32 fluid steps per period (2 per control
interval), the force bound given (no calibration), episodes of a few intervals. Skipped
without torch."""

import argparse
import json
import os
import runpy
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import gymnasium as gym  # noqa: E402

import micropump_env  # noqa: E402, F401
from agents.apg import (  # noqa: E402
    add_arguments,
    load_apg_policy,
    make_policy,
    rollout_window,
    run_from_args,
    train_apg,
)
from agents.submissions import apg_identity  # noqa: E402
from solvers.io import sha256_file  # noqa: E402

TINY = {"case": "V", "steps_per_period": 32, "P": 4.0e5}  # P given: no calibration
OBS, ACT = 39, 6


@pytest.fixture(scope="module")
def venv():
    env = gym.make_vec("PeristalticPump-v1", num_envs=2, backend="torch",
                       max_episode_steps=8, **TINY)
    yield env
    env.close()


def _policy(scale: float = 1.0, seed: int = 0):
    """A policy whose actions are far from zero (the head's weights scaled up)."""
    p = make_policy(OBS, ACT, hidden=(16, 16), seed=seed)
    with torch.no_grad():
        p.head.weight.mul_(scale)
    return p


def _window_loss(policy, venv, n: int, seed: int = 0):
    venv.reset(seed=seed)
    w = rollout_window(policy, venv.control, torch.zeros(2, dtype=torch.float64), n)
    return -w["rewards"].sum() / 2, w


def test_observation_on_backend_is_the_envs(venv):
    policy = _policy(50.0)
    _, w = _window_loss(policy, venv, 3)
    ours = venv.control.observe_on_backend(w["last_Q"]).detach().numpy()
    theirs = venv.control.observe()
    assert ours.shape == theirs.shape == (2, OBS)
    assert np.abs(ours - theirs).max() <= 1e-6 * np.abs(theirs).max()  # float32 round-off
    assert np.abs(ours[:, 18:36]).max() > 0  # velocities seen: the particles move


def test_window_gradient_agrees_with_central_difference(venv):
    policy = _policy(50.0)
    loss, _ = _window_loss(policy, venv, 3)
    policy.zero_grad()
    loss.backward()
    checked = 0
    for param, idx in ((policy.head.bias, (2,)), (policy.body[0].weight, (5, 37))):
        g = float(param.grad[idx])
        h = 1e-5
        with torch.no_grad():
            param[idx] += h
            up = float(_window_loss(policy, venv, 3)[0])
            param[idx] -= 2 * h
            down = float(_window_loss(policy, venv, 3)[0])
            param[idx] += h
        fd = (up - down) / (2 * h)
        assert abs(fd) > 0
        assert abs(g - fd) <= 1e-6 * abs(fd), (idx, g, fd)
        checked += 1
    assert checked == 2


def test_detach_cuts_the_graph_and_keeps_the_state(venv):
    policy = _policy(50.0)
    with torch.no_grad():  # the reference: 4 intervals without a cut
        _, ref = _window_loss(policy, venv, 4)
    venv.reset(seed=0)
    w1 = rollout_window(policy, venv.control, torch.zeros(2, dtype=torch.float64), 2)
    (-w1["rewards"].sum()).backward()
    venv.control.pump.detach()
    sim = venv.control.pump.sim
    assert not any(torch.is_tensor(v) and v.requires_grad
                   for obj in (venv.control.pump, sim, sim.ns) for v in vars(obj).values())
    policy.zero_grad()
    w2 = rollout_window(policy, venv.control, w1["last_Q"].detach(), 2)
    (-w2["rewards"].sum()).backward()  # a fresh graph from the cut (no second backward)
    both = torch.cat([w1["rewards"], w2["rewards"]]).detach()
    np.testing.assert_allclose(both.numpy(), ref["rewards"].numpy(), rtol=1e-12, atol=1e-15)
    assert policy.head.bias.grad.abs().sum() > 0


def test_a_few_updates_raise_the_return(venv):
    policy = _policy(1.0)
    opt = torch.optim.Adam(policy.parameters(), lr=0.02)
    first = None
    for _ in range(6):
        loss, _ = _window_loss(policy, venv, 4)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last = float(_window_loss(policy, venv, 4)[0])
    assert -last > -first + 1e-3, (first, last)  # the return (-loss) rose


def _train(out, steps, **kw):
    return train_apg(str(out), env_kwargs=TINY, num_envs=2, horizon=2, steps=steps,
                     episode_steps=4, n_eval=1, lr=0.01, hidden=(16, 16), progress=False,
                     **kw)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("apg") / "run"
    return out, _train(out, 16)


def test_training_writes_a_run_whose_policy_loads(tiny_run):
    out, s = tiny_run
    assert s["steps_done"] == 16 and s["updates"] == 4 and s["episodes"] == 2
    for name in ("meta.json", "policy.pt", "checkpoint.pt", "progress.jsonl", "tb"):
        assert (out / name).exists(), name
    meta = json.loads((out / "meta.json").read_text())
    assert meta["algo"] == "apg" and meta["final_eval"]["env"] == "numpy"
    fe = meta["final_eval"]
    R, base = fe["mean_return"], fe["baseline_return"]
    if base > 0:
        assert np.isclose(fe["over_baseline"], R / base)
    else:  # a ratio to a baseline that pumps backwards means nothing (agents.ratios)
        assert fe["over_baseline"] is None
        assert np.isclose(fe["improvement_over_abs_baseline"], (R - base) / abs(base))
    # the numpy env's evaluation of the saved policy is the torch evaluation's (float32 obs)
    assert np.isclose(fe["mean_return"], meta["last_eval"]["mean_return"], rtol=1e-4)
    # the policy file's record, as an SB3 run's (the leaderboard checks the file against it)
    assert meta["saved"] == {"run_id": meta["run_id"], "steps": 16,
                             "files": {"policy.pt": sha256_file(out / "policy.pt")}}
    assert meta["provenance"]["env_spec"]["id"] == meta["env_id"]
    assert "resumed_provenance" not in meta  # not resumed
    rows = [json.loads(r) for r in (out / "progress.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [8, 16]
    assert [h["env_steps"] for h in meta["history"]] == [0, 8, 16]
    actor = load_apg_policy(str(out))
    env = gym.make("PeristalticPump-v1", **actor.env_kwargs)
    obs, _ = env.reset(seed=3)
    a = actor(obs)
    assert a.shape == (ACT,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    assert actor(np.stack([obs, obs])).shape == (2, ACT)
    env.step(a)
    with pytest.raises(ValueError, match="observation of shape"):
        actor(np.zeros(5))
    with pytest.raises(FileExistsError, match="already holds"):
        _train(out, 16)
    with pytest.raises(ValueError, match="already at 16"):
        train_apg(str(out), resume=True, progress=False)


def test_resume_continues_to_the_state_of_an_uninterrupted_run(tmp_path):
    straight = _train(tmp_path / "a", 24)
    _train(tmp_path / "b", 8)
    early = (tmp_path / "b" / "policy.pt").read_bytes()  # the policy at 8 steps
    resumed = train_apg(str(tmp_path / "b"), steps=24, resume=True, progress=False)
    assert resumed["resumed_from"] == [8] and resumed["steps_done"] == 24
    # each resume records the code it ran, as SB3 and RLlib resumes do
    meta = json.loads((tmp_path / "b" / "meta.json").read_text())
    (again,) = meta["resumed_provenance"]
    assert again["env_spec"]["id"] == meta["env_id"] and {"version", "commit"} <= set(again)
    assert meta["saved"]["steps"] == 24 and meta["saved"]["files"]["policy.pt"] == \
        sha256_file(tmp_path / "b" / "policy.pt")
    # the run's own earlier policy put back (the same run id): refused by its SHA-256
    (tmp_path / "b" / "policy.pt").write_bytes(early)
    with pytest.raises(ValueError, match="SHA-256 differs"):
        apg_identity(str(tmp_path / "b"), meta)
    pa = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    pb = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    for k, v in pa["policy"].items():
        assert torch.equal(v, pb["policy"][k]), k
    sa, sb = pa["optimizer"]["state"], pb["optimizer"]["state"]
    for k in sa:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(sa[k][name], sb[k][name]), (k, name)
    assert pa["rngs"] == pb["rngs"]
    assert ([h["mean_return"] for h in straight["history"]]
            == [h["mean_return"] for h in resumed["history"]])
    assert straight["final_eval"]["mean_return"] == resumed["final_eval"]["mean_return"]


def test_command_line_options(tmp_path):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "cli"
    args = parser.parse_args(["--env-kwargs", json.dumps(TINY), "--num-envs", "2",
                              "--horizon", "4", "--steps", "5", "--episode-steps", "4",
                              "--n-eval", "1", "--hidden", "8", "--out", str(out), "--json"])
    s = run_from_args(args)
    assert s["steps_done"] == 8 and s["hidden"] == [8] and s["horizon"] == 4  # whole episodes
    assert (out / "policy.pt").is_file()
    with pytest.raises(ValueError, match="horizon=0"):
        train_apg(str(tmp_path / "bad"), env_kwargs=TINY, horizon=0, progress=False)
    with pytest.raises(ValueError, match="backend"):
        train_apg(str(tmp_path / "bad"), env_kwargs={**TINY, "backend": "torch"},
                  progress=False)


def test_the_example_plays_a_trained_run(tiny_run, capsys, monkeypatch):
    out, s = tiny_run
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    monkeypatch.setattr(sys, "argv", ["apg_case_v.py", "--play", str(out), "--seed", "123"])
    capsys.readouterr()
    runpy.run_path(os.path.join(root, "examples", "apg_case_v.py"), run_name="__main__")
    played = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # the example's episode is the final evaluation's (seed 123, the run's horizon)
    assert np.isclose(played["return"], s["final_eval"]["returns"][0], rtol=1e-9)
    assert np.isclose(played["paper_drive_return"], s["final_eval"]["baseline_returns"][0])
