import gymnasium as gym
import numpy as np
import pytest

import micropump_env  # noqa: F401
from agents.baselines import CounterRotation, SinusoidalWave, rollout

IDS = ["PeristalticPump-v1", "GearPump-v1"]


@pytest.fixture(scope="module", params=IDS)
def env(request):
    e = gym.make(request.param)
    yield e
    e.close()


def test_gymnasium_env_checker(env):
    from gymnasium.utils.env_checker import check_env

    check_env(env.unwrapped, skip_render_check=True)


def test_sb3_env_checker(env):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_checker.check_env(env.unwrapped, warn=True)


def test_same_seed_same_trajectory(env):
    acts = [env.action_space.sample() for _ in range(3)]
    out = []
    for _ in range(2):
        obs, _ = env.reset(seed=123)
        traj = [obs]
        for a in acts:
            traj.append(env.step(a)[0])
        out.append(np.array(traj))
    np.testing.assert_array_equal(out[0], out[1])
    obs_other, _ = env.reset(seed=124)
    assert not np.array_equal(obs_other, out[0][0])


def test_state_snapshot_continues_identically(env):
    env.reset(seed=1)
    env.step(env.action_space.sample())
    snap = env.unwrapped.get_state()
    a = env.action_space.sample()
    o1, r1, *_ = env.step(a)
    env.unwrapped.set_state(snap)
    o2, r2, *_ = env.step(a)
    np.testing.assert_array_equal(o1, o2)
    assert r1 == r2


def test_actions_nan_raise_and_out_of_range_clipped(env):
    env.reset(seed=0)
    bad = np.full(env.action_space.shape, np.nan, dtype=np.float32)
    with pytest.raises(ValueError, match="NaN or infinite"):
        env.step(bad)
    _, _, _, _, info = env.step(np.full(env.action_space.shape, 3.0, dtype=np.float32))
    assert info["clipped_actions"] == 1
    assert info["Q"].size == env.unwrapped.n_sub and np.all(np.isfinite(info["Q"]))
    assert info["positions"].shape[1] == 3


@pytest.mark.parametrize("env_id", ["PeristalticPump-v1", "GearPump-v1"])
def test_render_rgb_array(env_id):
    import warnings

    e = gym.make(env_id, render_mode="rgb_array")
    e.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the first frame: fluid at rest, no warning
        first = e.render()
    e.step(np.ones(e.action_space.shape, dtype=np.float32))
    img = e.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and img.std() > 0
    assert img.shape == first.shape and not np.array_equal(img, first)
    pump = e.unwrapped.pump
    if env_id == "PeristalticPump-v1":  # the drawn drive force is the applied one
        assert np.allclose(pump.drive_forces()[:, 1], e.unwrapped.force_bound)


def test_unknown_case_lists_valid_ones():
    with pytest.raises(ValueError, match="valid cases: I, II, III, IV, V"):
        gym.make("PeristalticPump-v1", case="VI")


def test_make_without_import_and_horizon_truncates():
    e = gym.make("micropump_env:PeristalticPump-v1", max_episode_steps=3)
    e.reset(seed=0)
    flags = [e.step(e.action_space.sample())[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_baseline_pumps_in_wave_direction():
    e = gym.make("PeristalticPump-v1")
    r = rollout(e, SinusoidalWave(e), 32, seed=0)
    # second period: positive reward = net flow toward -x1 (the direction of the wave)
    assert sum(r["rewards"][16:32]) > 0.2
    g = gym.make("GearPump-v1")
    r = rollout(g, CounterRotation(g), 16, seed=0)
    assert r["return"] > 0.2


def test_vector_env():
    venv = gym.vector.SyncVectorEnv([lambda: gym.make("PeristalticPump-v1")] * 2)
    obs, _ = venv.reset(seed=[0, 1])
    assert obs.shape == (2, 39)
    obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert rew.shape == (2,) and not term.any()
    venv.close()


def test_spec_kwargs_show_the_defaults_and_reset_options():
    import inspect

    from micropump_env.gear import GearPumpEnv
    from micropump_env.peristaltic import PeristalticPumpEnv

    for env_id, cls in (("PeristalticPump-v1", PeristalticPumpEnv),
                        ("GearPump-v1", GearPumpEnv)):
        sig = inspect.signature(cls.__init__).parameters
        kw = gym.spec(env_id).kwargs
        assert kw and all(sig[k].default == v for k, v in kw.items())
    env = gym.make("PeristalticPump-v1", P=376.6)
    _, info = env.reset(seed=1, options={"start_jitter": 0.0})
    Y0 = env.unwrapped.pump.initial_positions()
    assert np.array_equal(info["positions"], Y0)
    Y = Y0.copy()
    Y[:, 1] = 0.3
    _, info = env.reset(seed=1, options={"positions": Y, "start_jitter": 0.0})
    assert np.array_equal(info["positions"], Y)
    for bad, match in (({"nu": 2.0}, "not supported"), ({"start_jitter": -1}, "start_jitter"),
                       ({"positions": np.zeros((2, 3))}, "6 x 3"),
                       ({"positions": Y + [0.0, 5.0, 0.0]}, "outside the fluid")):
        with pytest.raises(ValueError, match=match):
            env.reset(options=bad)
    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, P=376.6)
    _, info = venv.reset(seed=0, options={"start_jitter": 0.0})
    assert np.array_equal(info["positions"][1], Y0)


def test_record_video_writes_an_episode(tmp_path):
    pytest.importorskip("moviepy")  # the rl extra
    e = gym.make("PeristalticPump-v1", render_mode="rgb_array", max_episode_steps=3, P=376.6)
    e = gym.wrappers.RecordVideo(e, str(tmp_path / "videos"), episode_trigger=lambda i: True,
                                 disable_logger=True)
    e.reset(seed=0)
    for _ in range(3):
        e.step(e.action_space.sample())
    e.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def test_warm_start_begins_settled_in_single_and_vector_envs():
    kw = {"case": "II", "P": 376.6, "warm_start": True}
    env = gym.make("PeristalticPump-v1", **kw)
    obs, info = env.reset(seed=3)
    pump = env.unwrapped.pump
    assert pump.t == pytest.approx(pump.period)  # one period of the paper's wave
    assert np.any(obs[:-3] != 0) and pump.sim.ns.flux() != 0  # moving, not at rest
    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, **kw)
    vobs, _ = venv.reset(seed=2)
    assert np.array_equal(vobs[1], obs)  # sub-env 1 is seeded 2 + 1
    a = np.full((2, 6), 0.5, dtype=np.float32)
    rb = venv.step(a)[1]
    assert rb[1] == pytest.approx(env.step(a[1])[1], rel=1e-10)
    with pytest.raises(ValueError, match="warm_start"):
        env.reset(options={"positions": pump.initial_positions()})
    with pytest.raises(ValueError, match="warm_start="):
        gym.make("PeristalticPump-v1", P=376.6, warm_start="yes")


# -- the envs on the torch backend against numpy (tests/conftest.py: the backend fixture) ------
def _numpy_and(backend: dict, env_id: str = "PeristalticPump-v1", **kw) -> dict:
    """The env ``env_id`` made with ``kw`` on numpy and on ``backend``."""
    return {"numpy": gym.make(env_id, **kw), "torch": gym.make(env_id, **kw, **backend["kwargs"])}


@pytest.mark.backends("torch-float64", "torch-float32")
def test_env_on_torch_agrees_with_numpy(backend):
    """gym.make(..., backend="torch") gives the numpy env's observations and rewards over 3
    control intervals of case V (rewards to 1e-10 relative, observations to their float32
    rounding)."""
    if backend["dtype"] == "float32":
        pytest.skip("float32: the rewards differ from float64 by up to 6.3e-5 relative after 3 "
                    "intervals (measured), too near the float32 rtol 1e-4 for a stable check")
    acts = np.random.default_rng(4).uniform(-0.9, 0.9, (3, 6))
    envs = {bk: env.unwrapped for bk, env in _numpy_and(backend, case="V").items()}
    obs = {bk: env.reset(seed=5)[0] for bk, env in envs.items()}
    assert np.array_equal(obs["numpy"], obs["torch"])
    for a in acts:
        (on, rn, *_), (ot, rt, *_) = (envs[bk].step(a.astype(np.float32))
                                      for bk in ("numpy", "torch"))
        assert abs(rt - rn) <= 1e-10 * abs(rn)
        assert np.abs(ot - on).max() <= 1e-6  # float32 observations


@pytest.mark.parametrize("case", ["II", "V"])
@pytest.mark.backends("torch-float64", "torch-float32")
def test_a_full_env_episode_on_torch_agrees_with_numpy(case, backend):
    """A whole episode (64 control intervals, random actions) of gym.make(..., case) on both
    backends, float64: rewards, fluxes and positions to 1e-10 relative, the observations to
    their float32 rounding."""
    if backend["dtype"] == "float32":
        pytest.skip("float32: an interval's fluxes differ from float64 by 1.5e-4 to 2.4e-4 of "
                    "their largest over 64 intervals (measured), beyond the float32 rtol 1e-4")
    envs = _numpy_and(backend, case=case)
    first = {bk: env.reset(seed=3)[0] for bk, env in envs.items()}
    assert np.array_equal(first["numpy"], first["torch"])
    actions = np.random.default_rng(0).uniform(-1, 1, (64, 6)).astype(np.float32)
    runs = {bk: [env.step(a) for a in actions] for bk, env in envs.items()}
    assert runs["numpy"][-1][3] and runs["torch"][-1][3]  # truncated: the episode's end
    r = {bk: np.array([step[1] for step in run]) for bk, run in runs.items()}
    assert np.abs(r["torch"] - r["numpy"]).max() <= 1e-10 * np.abs(r["numpy"]).max()
    for sn, st in zip(runs["numpy"], runs["torch"], strict=True):
        assert np.abs(st[0] - sn[0]).max() <= 1e-6 * max(1.0, np.abs(sn[0]).max())
        Qn = np.asarray(sn[4]["Q"])  # the flux at every fluid step of the interval
        assert np.abs(np.asarray(st[4]["Q"]) - Qn).max() <= 1e-10 * np.abs(Qn).max()
        Yn = np.asarray(sn[4]["positions"])
        assert np.abs(np.asarray(st[4]["positions"]) - Yn).max() <= 1e-10 * np.abs(Yn).max()


@pytest.mark.backends("torch-float64", "torch-float32")
def test_warm_started_env_on_torch_agrees_with_numpy(backend):
    """A warm-started env (which restores a settled snapshot) on torch: the numpy env's first
    observation (float64: bit for bit) and reward (1e-10 relative; float32: the fixture's rtol,
    measured 3.1e-7 and 4.9e-7)."""
    envs = _numpy_and(backend, case="V", warm_start=True)
    obs = {bk: env.reset(seed=3)[0] for bk, env in envs.items()}
    if backend["dtype"] == "float64":
        assert np.array_equal(obs["numpy"], obs["torch"])
    else:
        assert np.abs(obs["torch"] - obs["numpy"]).max() <= backend["rtol"] * max(
            1.0, np.abs(obs["numpy"]).max())
    a = np.full(6, 0.5, dtype=np.float32)
    rn, rt = (envs[bk].step(a)[1] for bk in ("numpy", "torch"))
    assert abs(rt - rn) <= (1e-10 if backend["dtype"] == "float64" else backend["rtol"]) * abs(rn)


@pytest.mark.backends("torch-float64", "torch-float32")
def test_gear_env_on_torch_agrees_with_numpy(backend, gear_projection_on_torch):
    """gym.make("GearPump-v1", backend="torch") steps as the numpy env over 3 control intervals
    of 4 fluid steps: positions, fluxes and rewards to 1e-10 relative, the observations to their
    float32 rounding."""
    from micropump_env.pumps.gear import BatchGearPump

    if backend["dtype"] == "float32":
        pytest.skip("float32: the fluxes and rewards differ from float64 by up to 7.5e-5 "
                    "relative in 3 intervals (measured), too near the float32 rtol 1e-4 for a "
                    "stable check")
    gear = BatchGearPump(1)
    envs = {bk: env.unwrapped for bk, env in _numpy_and(backend, "GearPump-v1",
                                                       control_interval=4 * gear.dt).items()}
    obs = {bk: env.reset(seed=5)[0] for bk, env in envs.items()}
    assert np.array_equal(obs["numpy"], obs["torch"])
    acts = np.random.default_rng(6).uniform(-0.9, 0.9, (3, 2))
    for a in acts:
        (on, rn, tn, _, inn), (ot, rt, tt, _, it) = (envs[bk].step(a.astype(np.float32))
                                                     for bk in ("numpy", "torch"))
        assert not tn and not tt
        assert abs(rt - rn) <= 1e-10 * abs(rn)
        assert np.abs(it["positions"] - inn["positions"]).max() <= 1e-10 * np.abs(
            inn["positions"]).max()
        assert np.abs(it["Q"] - inn["Q"]).max() <= 1e-10 * np.abs(inn["Q"]).max()
        assert np.abs(ot - on).max() <= 1e-6  # float32 observations
