"""The native batched vector environments: agreement with single environments, Gymnasium's
vector conventions, per-pump failures, and the vectorization modes."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

import micropump_env  # noqa: F401
from micropump_env.vector import INFO_KEYS

# drive amplitudes given, so no test waits for a calibration
KW = {"PeristalticPump-v1": {"case": "II", "P": 376.6}, "GearPump-v1": {}}


def _run_pair(env_id: str, kw: dict, B: int, steps: int, seed: int = 3):
    venv = gym.make_vec(env_id, num_envs=B, **kw)
    singles = [gym.make(env_id, **kw) for _ in range(B)]
    obs_b, _ = venv.reset(seed=seed)
    obs_s = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)])
    rng = np.random.default_rng(seed)
    out = {"obs": [(obs_b, obs_s)], "rew": [], "Q": []}
    for _ in range(steps):
        a = rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
        ob, rb, tb, trb, ib = venv.step(a)
        res = [e.step(a[i]) for i, e in enumerate(singles)]
        out["obs"].append((ob, np.stack([r[0] for r in res])))
        out["rew"].append((rb, np.array([r[1] for r in res])))
        out["Q"].append((ib["Q"], np.stack([r[4]["Q"] for r in res])))
        assert not tb.any()
        assert (trb == np.array([r[3] for r in res])).all()
    venv.close()
    return out


def _rel(pairs):
    num = max(float(np.abs(np.asarray(b, float) - np.asarray(s, float)).max()) for b, s in pairs)
    den = max(float(np.abs(np.asarray(s, float)).max()) for _, s in pairs)
    return num / den


@pytest.mark.parametrize("env_id, kw, steps", [
    ("PeristalticPump-v1", KW["PeristalticPump-v1"], 64),  # a full episode
    ("PeristalticPump-v1", {"case": "V", "P": 4.0e5}, 24),  # quasi-steady Stokes
    ("GearPump-v1", KW["GearPump-v1"], 16),
])
def test_batched_agrees_with_single_envs(env_id, kw, steps, backend):
    """B pumps in lockstep are B single pumps, on every backend (torch: a quarter of the
    steps)."""
    if backend["name"] == "torch":
        steps = max(4, steps // 4)
    out = _run_pair(env_id, {**kw, **backend["kwargs"]}, 2, steps)
    assert _rel(out["obs"]) < max(1e-6, backend["rtol"])  # float32 observations
    assert _rel(out["rew"]) < backend["rtol"]
    assert _rel(out["Q"]) < backend["rtol"]


def test_vector_conventions_spaces_seeding_infos_autoreset():
    B = 4
    venv = gym.make_vec("PeristalticPump-v1", num_envs=B, max_episode_steps=3,
                        **KW["PeristalticPump-v1"])
    single = gym.make("PeristalticPump-v1", **KW["PeristalticPump-v1"])
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.single_action_space == single.action_space
    assert venv.action_space == batch_space(single.action_space, B)
    assert venv.observation_space == batch_space(single.observation_space, B)
    obs, info = venv.reset(seed=11)
    assert obs in venv.observation_space
    # reset(seed=s) seeds sub-environment i with s + i
    np.testing.assert_array_equal(obs[2], single.reset(seed=13)[0])
    keys = None
    for k in range(5):
        obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
        assert obs.shape == (B, *single.observation_space.shape) and rew.shape == (B,)
        assert set(info) == (keys or set(info)) and info["Q"].shape == (B, single.unwrapped.n_sub)
        keys = set(info)
        assert all(info["_" + key].shape == (B,) for key in INFO_KEYS)
        if k == 2:
            assert trunc.all() and not term.any()  # the horizon
        if k == 3:  # next-step autoreset: the step after the horizon resets, reward 0
            assert (rew == 0).all() and not trunc.any() and not info["_Q"].any()
            # ... and returns the reset state: t = 0 (sin 0, cos 1), no last flux
            np.testing.assert_array_equal(obs[:, -3:], np.tile([0.0, 1.0, 0.0], (B, 1)))
            assert (info["t"] == 0).all()
    venv.close()


def test_reset_mask_resets_only_those_envs():
    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, **KW["PeristalticPump-v1"])
    venv.reset(seed=0)
    obs, *_ = venv.step(np.zeros(venv.action_space.shape, np.float32))
    obs2, info = venv.reset(options={"reset_mask": np.array([True, False])})
    assert (obs2[1] == obs[1]).all() and not (obs2[0] == obs[0]).all()
    assert info["_t"].tolist() == [True, False]
    with pytest.raises(ValueError, match="not supported"):
        venv.reset(options={"what": 1})


def test_same_step_autoreset_gives_final_obs():
    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, max_episode_steps=2,
                        autoreset_mode="SameStep", **KW["PeristalticPump-v1"])
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    venv.reset(seed=0)
    a = np.zeros(venv.action_space.shape, np.float32)
    venv.step(a)
    obs, rew, term, trunc, info = venv.step(a)
    assert trunc.all() and info["_final_obs"].all()
    assert not np.allclose(info["final_obs"], obs)  # obs is already the reset one


def test_one_failing_pump_ends_only_its_episode(backend):
    """A drive far beyond the force bound slams env 0's particles into the wall (CFL limit):
    env 0 terminates with the reason, env 1 runs on unchanged, on every backend."""
    kw = dict(KW["PeristalticPump-v1"], force_bound=376.6 * 60, **backend["kwargs"])
    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, **kw)
    ref = gym.make("PeristalticPump-v1", **kw)
    venv.reset(seed=0)
    ref.reset(seed=1)
    calm = np.zeros(6, np.float32)
    for _ in range(12):
        a = np.stack([np.where(np.arange(6) % 2, 1.0, -1.0).astype(np.float32), calm])
        obs, rew, term, trunc, info = venv.step(a)
        r_obs, r_rew, *_ = ref.step(calm)
        np.testing.assert_allclose(obs[1], r_obs, rtol=max(1e-6, backend["rtol"]), atol=1e-7)
        if term[0]:
            break
    assert term[0] and not term[1] and info["_reason"][0] and info["reason"][0]
    assert np.isnan(info["Q"][0]).any() or info["reason"][0]


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_sync_and_async_still_work(mode):
    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, vectorization_mode=mode,
                        **KW["PeristalticPump-v1"])
    venv.reset(seed=0)
    obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert obs.shape == (2, 39) and rew.shape == (2,)
    venv.close()


def test_batched_cmaes_evaluator_matches_serial():
    from agents.evaluators import BatchedEvaluator, DriveObjective, SerialEvaluator

    obj = DriveObjective("PeristalticPump-v1", {"P": 376.6}, K=1, periods=2, space="wave")
    x0 = obj.baseline()
    lo, hi = obj.drive().bounds()
    rng = np.random.default_rng(0)
    xs = [x0] + [np.clip(x0 + 0.1 * rng.standard_normal(x0.size) * (hi - lo), lo, hi)
                 for _ in range(2)]
    serial = SerialEvaluator().map(obj, xs)
    batched = BatchedEvaluator().map(obj, xs)
    for s, b in zip(serial, batched):
        assert abs(s["Q_over_a3omega"] - b["Q_over_a3omega"]) < 1e-10 * abs(s["Q_over_a3omega"])
        assert abs(s["mean_power"] - b["mean_power"]) < 1e-10 * abs(s["mean_power"])


def test_sb3_ppo_smoke_on_the_batched_env(tmp_path):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.vec_env import make_batched_vec_env

    vec = VecNormalize(make_batched_vec_env("PeristalticPump-v1", 4, seed=0,
                                            env_kwargs={"P": 376.6, "max_episode_steps": 8}))
    model = PPO("MlpPolicy", vec, n_steps=16, batch_size=32, n_epochs=1, seed=0)
    model.learn(total_timesteps=128)
    assert model.num_timesteps >= 128
    assert len(model.ep_info_buffer) > 0  # episodes ended (horizon 8) and were counted
    obs = vec.reset()
    assert obs.shape == (4, 39)
    vec.close()


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["sync", "vector_entry_point"])
def test_gear_failure_mid_interval_stacks(mode):
    """A gear env reset with seed 7 under random actions from an action space seeded 7 meets a
    CFL failure near step 61; its info still stacks (one Q entry per fluid step)."""
    venv = gym.make_vec("GearPump-v1", num_envs=2, vectorization_mode=mode)
    venv.reset(seed=7)
    venv.action_space.seed(7)
    n_sub = 32
    for _ in range(64):
        obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
        assert info["Q"].shape == (2, n_sub) and np.isfinite(rew).all()
        if term.any():
            assert info["reason"][np.argmax(term)]
            break
    venv.close()
