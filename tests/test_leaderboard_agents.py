"""Any agent on the leaderboard (issue 31, items 1 and 2; agents.submissions): a TD3 run, a
plain callable policy and an APG run, each trained a little on a task, scored by `micropump
leaderboard` next to a shipped run; the budgets "at most N steps" (a 2,048-step run competes
at 4,096, a run over every budget is refused with the budgets named); the stored evaluations
keyed by what they depend on; and folders that must not be scored, each refused in one line.

The protocol is made small as in tests/test_leaderboard.py (2 episodes of 2 control
intervals), its budgets the leaderboard's own."""

import contextlib
import importlib
import io
import json
import os
import shutil
import sys
import time

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import micropump_env  # noqa: E402, F401  (registers the ids)
from agents import leaderboard as lb  # noqa: E402
from agents.submissions import (  # noqa: E402
    TORCHSCRIPT_REFUSAL,
    mlp_policy,
    save_callable_run,
    save_sb3_run,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = {"episodes": 2, "horizon": 2, "bootstrap": 200, "min_seeds": 2}  # the budgets: BUDGETS
CASE_II = next(t for t, v in lb.TASKS.items() if v["title"].startswith("case II"))
SHIPPED = os.path.join(ROOT, "results", "runs", "lb32k_caseII_sac_s0")  # SAC, 32,768 steps
OBS, ACT = 39, 6  # the peristaltic pump's observation and action sizes
# an installed module of policies (on sys.path, outside every run folder)
POLICIES = '''
import numpy as np


def linear(weights, observation_space, action_space, gain=1.0):
    W = np.asarray(weights["W"])

    def policy(obs):
        return np.tanh(gain * (W @ np.asarray(obs, dtype=float)))
    return policy
'''
HOSTILE = '''
import pathlib
pathlib.Path({marker!r}).touch()


def make(weights, observation_space, action_space):
    return lambda obs: obs[:6]
'''


def _meta(folder) -> dict:
    return json.loads((folder / "meta.json").read_text())


def _set_meta(folder, **changes) -> None:
    (folder / "meta.json").write_text(json.dumps({**_meta(folder), **changes}))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A folder on sys.path holding ``mp_test_policies`` (the installed environment)."""
    d = tmp_path_factory.mktemp("site")
    (d / "mp_test_policies.py").write_text(POLICIES)
    sys.path.insert(0, str(d))
    importlib.invalidate_caches()
    yield d
    sys.path.remove(str(d))
    sys.modules.pop("mp_test_policies", None)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, site) -> dict:
    """Run folders trained a little on the case-II task: TD3 (SB3, 256 steps), a linear
    callable (random search, 4 episodes = 256 steps), APG (4 steps), and a copy of the
    shipped SAC run (32,768 steps)."""
    import gymnasium as gym
    from stable_baselines3 import PPO, TD3
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from agents.apg import train_apg

    base = tmp_path_factory.mktemp("runs")
    out = {}
    venv = VecNormalize(DummyVecEnv([lambda: gym.make(CASE_II)]), norm_reward=False)
    t0 = time.perf_counter()
    td3 = TD3("MlpPolicy", venv, learning_starts=64, batch_size=32, buffer_size=1024,
              policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu")
    td3.learn(256)
    save_sb3_run(td3, str(base / "td3_s0"), CASE_II, venv=venv,
                 wall_s=time.perf_counter() - t0)
    out["td3"] = base / "td3_s0"
    # an untrained PPO of 2,048 steps (its model and meta.json say so: the leaderboard checks
    # the one against the other) and one over every budget
    for name, seed, steps in (("ppo_2k", 5, 2048), ("ppo_over", 6, 100_000)):
        model = PPO("MlpPolicy", venv, n_steps=64, seed=seed, device="cpu")
        model.num_timesteps = steps
        save_sb3_run(model, str(base / name), CASE_II, venv=venv)
        out[name] = base / name
    venv.close()

    env = gym.make(CASE_II)  # the callable: the best of 4 random linear policies
    rng = np.random.default_rng(0)
    best, steps, t0 = None, 0, time.perf_counter()
    for k in range(4):
        W = rng.normal(0.0, 0.05, (ACT, OBS))
        obs, _ = env.reset(seed=k)
        ret, done = 0.0, False
        while not done:
            obs, r, te, tr, _ = env.step(np.tanh(W @ obs))
            ret, done, steps = ret + r, te or tr, steps + 1
        if best is None or ret > best[0]:
            best = (ret, W)
    env.close()
    save_callable_run(str(base / "linear_s0"), "mp_test_policies:linear", CASE_II, seed=0,
                      steps_done=steps, weights={"W": best[1]}, algo="linear-rs",
                      policy_kwargs={"gain": 1.0}, wall_s=time.perf_counter() - t0)
    out["linear"] = base / "linear_s0"
    # the project's MLP callable (no --callable needed), built from a torch-like state dict
    layers = {"0.weight": rng.normal(0, 0.1, (8, OBS)), "0.bias": np.zeros(8),
              "2.weight": rng.normal(0, 0.1, (ACT, 8)), "2.bias": np.zeros(ACT)}
    save_callable_run(str(base / "mlp_s0"), "agents.submissions:mlp_policy", CASE_II, seed=0,
                      steps_done=0, weights=layers, algo="mlp-built")
    out["mlp"] = base / "mlp_s0"

    train_apg(str(base / "apg_s0"), CASE_II, {}, num_envs=1, horizon=2, steps=4,
              episode_steps=2, n_eval=1, hidden=(8,), progress=False)
    out["apg"] = base / "apg_s0"

    shipped = base / "lb32k_caseII_sac_s0"
    shipped.mkdir()
    for name in ("meta.json", "model.zip", "vecnormalize.json"):
        shutil.copy(os.path.join(SHIPPED, name), shipped / name)
    out["shipped"] = shipped
    return out


def _hostile(base, runs: dict, marker) -> dict:
    """Folders that must not be scored: {name: (folder, the words of its refusal)}."""
    out = {}

    def callable_folder(name: str, callable_name: str) -> str:
        folder = base / name
        shutil.copytree(runs["linear"], folder)
        _set_meta(folder, callable=callable_name, seed=int(1 + len(out)))
        return folder

    out["not_importable"] = (callable_folder("h_absent", "mp_no_such_module:make"),
                             "module 'mp_no_such_module' is not importable")
    f = callable_folder("h_file", "submitted_policy:make")
    (f / "submitted_policy.py").write_text(HOSTILE.format(marker=str(marker)))
    out["a file in the folder"] = (f, "in the handed-in folder")
    f = callable_folder("h_package", "submitted_pkg.policy:make")
    (f / "submitted_pkg").mkdir()
    (f / "submitted_pkg" / "__init__.py").write_text(HOSTILE.format(marker=str(marker)))
    (f / "submitted_pkg" / "policy.py").write_text(HOSTILE.format(marker=str(marker)))
    out["a package in the folder"] = (f, "module 'submitted_pkg' is")
    out["not named by the user"] = (callable_folder("h_json", "json:dumps"),
                                    "imported only when you name it too")
    out["no source file"] = (callable_folder("h_os", "os:system"), "has no source file")
    out["a path"] = (callable_folder("h_path", "./submitted_policy.py:make"),
                     "not a module:function name")
    f = callable_folder("h_weights", "mp_test_policies:linear")
    np.savez(f / "weights.npz", W=np.zeros((ACT, OBS)))  # replaced: not the recorded file
    out["tampered weights"] = (f, "its SHA-256 differs from the one")
    f = base / "h_model"
    shutil.copytree(runs["td3"], f)
    with open(f / "model.zip", "ab") as fh:
        fh.write(b"\0")
    out["tampered model.zip"] = (f, "its SHA-256 differs from the one")
    f = base / "h_apg"
    shutil.copytree(runs["apg"], f)
    _set_meta(f, run_id="0" * 32)
    out["another training's policy.pt"] = (f, "of another training (its run_id")
    f = base / "h_jit"
    f.mkdir()
    (f / "policy.pt").write_bytes(b"PK\x03\x04 not read")
    (f / "meta.json").write_text(json.dumps({"backend": "torchscript", "algo": "mine",
                                             "env_id": CASE_II, "env_kwargs": {}, "seed": 0,
                                             "steps_done": 100}))
    out["TorchScript"] = (f, TORCHSCRIPT_REFUSAL)
    return out


@pytest.fixture(scope="module")
def board(runs, site, tmp_path_factory) -> dict:
    """`micropump leaderboard` over the runs, the hostile folders among them."""
    from micropump_env.cli import main

    base = tmp_path_factory.mktemp("board")
    marker = base / "HOSTILE_CODE_RAN"
    hostile = _hostile(base, runs, marker)
    folders = [str(f) for f in runs.values()] + [str(f) for f, _ in hostile.values()]
    grants = ["mp_test_policies:linear", "mp_no_such_module:make", "submitted_policy:make",
              "submitted_pkg.policy:make"]
    out, err = io.StringIO(), io.StringIO()
    protocol = lb.Protocol
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(lb, "Protocol", lambda: protocol(**TINY))  # the command's protocol
        # as if the leaderboard ran inside a submitted folder: its modules importable
        for f in (hostile["a file in the folder"][0], hostile["a package in the folder"][0]):
            mp.syspath_prepend(str(f))
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(["leaderboard", *folders, "--out", str(base / "lb"),
                       *[a for g in grants for a in ("--callable", g)]])
    table = json.loads((base / "lb" / "leaderboard.json").read_text())
    return {"rc": rc, "table": table, "stderr": err.getvalue(), "hostile": hostile,
            "marker": marker, "out": base / "lb"}


def _entries(board) -> dict:
    return {e["runs"][0]: e for e in board["table"]["tasks"][CASE_II]["entries"]}


@pytest.mark.slow
def test_td3_a_callable_and_apg_are_scored_next_to_a_shipped_run(board, runs):
    assert board["rc"] == 0
    rows = _entries(board)
    td3, linear, apg, shipped = (rows[n] for n in ("td3_s0", "linear_s0", "apg_s0",
                                                   "lb32k_caseII_sac_s0"))
    assert td3["recipe"].startswith("SB3 TD3 [") and td3["budget"] == 4096
    assert td3["steps"] == [256] and td3["interaction"][0]["backward_passes"] == 0
    assert td3["interaction"][0]["wall_s"] > 0
    assert linear["recipe"].startswith("linear-rs [") and linear["budget"] == 4096
    assert linear["steps"] == [256] and linear["interaction"][0]["backward_passes"] is None
    apg_meta = _meta(runs["apg"])
    assert apg["recipe"].startswith("APG [") and apg["budget"] == 4096
    assert apg["interaction"][0] == {"env_steps": 4, "backward_passes": apg_meta["updates"],
                                     "wall_s": apg_meta["wall_s"]}
    assert shipped["budget"] == 32768 and shipped["recipe"].startswith("SB3 SAC gSDE")
    mlp = rows["mlp_s0"]
    assert mlp["recipe"].startswith("mlp-built [") and mlp["budget"] == 4096
    for e in (td3, linear, apg, shipped, mlp):
        assert e["n_seeds"] == 1 and np.isfinite(e["iqm"])
    md = (board["out"] / "leaderboard.md").read_text()
    assert "| SB3 TD3 [" in md and "| linear-rs [" in md and "| APG [" in md
    # the interaction beside the score: steps, backward passes, wall time
    assert " | 256 steps, 0 backward, " in md and " | 256 steps, - backward, " in md
    assert f" | 4 steps, {apg_meta['updates']} backward, " in md
    assert board["table"]["protocol"]["version"] == "micropump-leaderboard-v2"


@pytest.mark.slow
def test_a_2048_step_run_competes_at_4096(board):
    e = _entries(board)["ppo_2k"]
    assert e["budget"] == 4096 and e["steps"] == [2048]


@pytest.mark.slow
def test_a_run_over_every_budget_is_refused_with_the_budgets_named(board):
    why = {s["run"]: s["why"] for s in board["table"]["skipped"]}
    expected = ("100,000 steps of interaction: over every budget of the protocol (at most "
                "4,096, 32,768, 98,304 steps)")
    assert why["ppo_over"] == expected
    assert f"not on the table: ppo_over: {expected}\n" in board["stderr"]


@pytest.mark.slow
def test_hostile_folders_are_refused_in_one_line_and_run_nothing(board):
    why = {s["run"]: s["why"] for s in board["table"]["skipped"]}
    lines = board["stderr"].splitlines()
    for case, (folder, words) in board["hostile"].items():
        name = folder.name
        assert name in why, case
        assert words in why[name], (case, why[name])
        assert "\n" not in why[name]
        assert sum(line.startswith(f"not on the table: {name}: ") for line in lines) == 1
    assert not board["marker"].exists()  # neither module in a submitted folder was imported
    assert "submitted_policy" not in sys.modules and "submitted_pkg" not in sys.modules
    on_table = {r for e in board["table"]["tasks"][CASE_II]["entries"] for r in e["runs"]}
    assert not on_table & {f.name for f, _ in board["hostile"].values()}


def test_placement_is_the_smallest_budget_not_exceeded():
    p = lb.Protocol()
    assert p.budgets == (4096, 32768, 98304)
    assert [p.placement(n) for n in (0, 2048, 4096, 4097, 32768, 65536, 98304, 98305)] == \
        [4096, 4096, 4096, 32768, 32768, 98304, 98304, None]
    for bad in ((), (4096, 4096), (32768, 4096), (0,), (1.5,)):
        with pytest.raises(ValueError, match="budgets="):
            lb.Protocol(budgets=bad)


def _untrained_ppo(folder, seed: int, steps: int = 128) -> str:
    """A `micropump train`-like PPO folder (with vecnormalize.pkl, as v1 keyed by)."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make(CASE_II)]))
    model = PPO("MlpPolicy", venv, n_steps=64, seed=seed, device="cpu")
    model.num_timesteps = steps  # (meta.json's steps_done is checked against it)
    save_sb3_run(model, str(folder), CASE_II, venv=venv)
    venv.save(str(folder / "vecnormalize.pkl"))
    venv.close()
    return str(folder)


def test_stored_evaluations_do_not_depend_on_the_budgets_and_v1_ones_are_reused(tmp_path):
    """The key of a stored evaluation is the episodes, the task and the files loaded: other
    budgets replay nothing; an evaluation stored by protocol v1 (its whole protocol in the
    key, the model as model.zip + vecnormalize.pkl) is reused, and rewritten with the key."""
    run = _untrained_ppo(tmp_path / "ppo_s0", 0)
    small = lb.Protocol(**{**TINY, "budgets": (128,)})
    out = tmp_path / "board"
    lb.build([run], str(out), small)
    stamp = {p.name: p.stat().st_mtime_ns for p in (out / "evaluations").iterdir()}
    again = lb.build([run], str(out), lb.Protocol(**{**TINY, "budgets": (64, 128, 256),
                                                      "min_seeds": 5}))
    assert {p.name: p.stat().st_mtime_ns for p in (out / "evaluations").iterdir()} == stamp
    assert again["tasks"][CASE_II]["entries"][0]["budget"] == 128
    # an evaluation as v1 stored it, its returns marked so that reuse shows
    v1_model = lb.fingerprint([os.path.join(run, "model.zip"),
                               os.path.join(run, "vecnormalize.pkl")])
    v1 = {"key": {"protocol": {**small.record(), "version": lb.PROTOCOL_V1}, "task": CASE_II,
                  "model": v1_model}, "returns": [1.5, 2.5], "terminated": 0}
    stored = out / "evaluations" / "run_ppo_s0.json"
    stored.write_text(json.dumps(v1))
    table = lb.build([run], str(out), small)
    (entry,) = table["tasks"][CASE_II]["entries"]
    assert entry["mean_return"] == pytest.approx(2.0)
    key = json.loads(stored.read_text())["key"]
    assert key["evaluation"] == small.evaluation() and "protocol" not in key
    # v1 of other episodes is not the same evaluation: replayed
    stored.write_text(json.dumps({**v1, "key": {**v1["key"], "protocol": {
        **v1["key"]["protocol"], "seed0": 5}}}))
    table = lb.build([run], str(out), small)
    assert table["tasks"][CASE_II]["entries"][0]["mean_return"] != pytest.approx(2.0)


@pytest.fixture(scope="module")
def task_env():
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make(CASE_II)]))
    venv.reset()
    for _ in range(3):  # statistics that are not the identity
        venv.step(np.zeros((1, ACT)))
    yield venv
    venv.close()


ALGOS = [("stable_baselines3", "A2C", {}),  # its RMSprop: policy_kwargs with a class
         ("stable_baselines3", "PPO", {"policy_kwargs": {"activation_fn": "ReLU"}}),
         ("stable_baselines3", "DDPG", {"buffer_size": 64}),
         ("stable_baselines3", "TD3", {"buffer_size": 64}),
         ("stable_baselines3", "SAC", {"buffer_size": 64, "use_sde": True}),
         ("sb3_contrib", "TQC", {"buffer_size": 64}), ("sb3_contrib", "TRPO", {}),
         ("sb3_contrib", "ARS", {}), ("sb3_contrib", "CrossQ", {"buffer_size": 64}),
         ("sb3_contrib", "RecurrentPPO", {})]


@pytest.mark.parametrize("package, algo, kwargs", ALGOS, ids=[a for _, a, _ in ALGOS])
def test_any_algorithm_class_loads_as_data_and_acts_as_sb3(tmp_path, task_env, package, algo,
                                                           kwargs):
    """Every algorithm class of stable-baselines3 and sb3-contrib (where installed) loads
    weights-only from its folder and acts as the model SB3 itself holds (bit for bit; a
    recurrent one with its state over the steps of an episode)."""
    import torch

    cls = getattr(pytest.importorskip(package), algo)
    policy = "MlpLstmPolicy" if algo == "RecurrentPPO" else "MlpPolicy"
    if "policy_kwargs" in kwargs:  # a class in policy_kwargs: read from SB3's readable copy
        kwargs = {**kwargs, "policy_kwargs": {"activation_fn": torch.nn.ReLU}}
    model = cls(policy, task_env, seed=3, device="cpu", **kwargs)
    folder = tmp_path / algo.lower()
    meta = save_sb3_run(model, str(folder), CASE_II, venv=task_env)
    assert meta["algo"] == algo.lower() and meta["hyperparams"]["policy"] == policy
    loaded = lb.run_policy(str(folder), meta)
    rng = np.random.default_rng(0)
    state, start = None, np.ones(4, dtype=bool)
    loaded.reset()
    for _ in range(3):
        obs = rng.normal(size=(4, OBS)).astype(np.float32)
        want, state = model.predict(task_env.normalize_obs(obs), state=state,
                                    episode_start=start, deterministic=True)
        start = np.zeros(4, dtype=bool)
        assert np.array_equal(loaded(obs), np.clip(want, -1.0, 1.0)), algo


def test_algorithm_names_and_a_missing_sb3_contrib(monkeypatch):
    from stable_baselines3 import TD3

    from agents.policy_files import algorithm_class

    assert algorithm_class("td3") is TD3 and algorithm_class("TD3") is TD3
    with pytest.raises(ValueError, match=r"algorithm 'os': not an algorithm class of "
                                         r"stable-baselines3 or sb3-contrib \(stable_baselines3: "
                                         r"a2c, ddpg, dqn, ppo, sac, td3"):
        algorithm_class("os")
    monkeypatch.setitem(sys.modules, "sb3_contrib", None)  # as where it is not installed
    with pytest.raises(ValueError, match="an algorithm of sb3-contrib, which is not installed "
                                         r"\(pip install sb3-contrib\)"):
        algorithm_class("tqc")
    with pytest.raises(ValueError, match=r"\(sb3-contrib is not installed\)"):
        algorithm_class("nope")


def test_mlp_policy_is_a_torch_mlp_from_its_state_dict_as_arrays(tmp_path):
    """The weights-only alternative to a TorchScript file: a torch.nn.Sequential's state dict
    saved as arrays, played by agents.submissions:mlp_policy, acts as the module."""
    import gymnasium as gym
    import torch

    net = torch.nn.Sequential(torch.nn.Linear(OBS, 16), torch.nn.Tanh(),
                              torch.nn.Linear(16, ACT)).double()
    np.savez(tmp_path / "w.npz", **{k: v.detach().numpy() for k, v in net.state_dict().items()})
    from agents.submissions import read_weights

    weights = read_weights((tmp_path / "w.npz").read_bytes(), "w.npz")
    spaces = (gym.spaces.Box(-np.inf, np.inf, (OBS,)), gym.spaces.Box(-1, 1, (ACT,)))
    policy = mlp_policy(weights, *spaces)
    obs = np.random.default_rng(1).normal(size=OBS)
    with torch.no_grad():
        want = torch.tanh(net(torch.as_tensor(obs))).numpy()
    np.testing.assert_allclose(policy(obs), want, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="taking 39 inputs"):
        mlp_policy({"0.weight": np.zeros((ACT, 5))}, *spaces)
    np.savez(tmp_path / "o.npz", a=np.array([object()], dtype=object))
    with pytest.raises(ValueError, match="not an npz archive of numeric arrays"):
        read_weights((tmp_path / "o.npz").read_bytes(), "o.npz")
