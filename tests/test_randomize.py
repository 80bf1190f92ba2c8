"""Domain randomization (randomize=): seeded draws at reset, applied to the pump, batched =
single, clear errors."""

import gymnasium as gym
import numpy as np
import pytest

import micropump_env  # noqa: F401
from micropump_env.randomize import LEVELS, check_randomize, draw

BATCHABLE = {"positions": 0.5, "trap_k": (0.5, 2.0), "force_bound": (0.7, 1.3)}


def test_draws_are_seeded_in_range_and_applied():
    env = gym.make("PeristalticPump-v1", randomize={**BATCHABLE, "nu": (0.5, 2.0),
                                                    "omega": (0.8, 1.25)})
    base = env.unwrapped
    nominal = base.control.nominal["cfg"]
    _, info = env.reset(seed=4)
    d = info["randomized"]
    _, info2 = env.reset(seed=4)
    assert info2["randomized"]["trap_k"] == d["trap_k"]  # same seed, same conditions
    np.testing.assert_array_equal(info2["randomized"]["positions"], d["positions"])
    seen = set()
    for s in range(12):
        _, info = env.reset(seed=s)
        d = info["randomized"]
        assert 0.5 <= d["trap_k"] <= 2.0 and 0.7 <= d["force_bound"] <= 1.3
        assert np.all(np.abs(d["positions"]) <= 0.5)
        lv = np.log(d["nu"] / 0.5) / np.log(4.0) * (LEVELS - 1)  # a discrete level
        assert abs(lv - round(lv)) < 1e-9
        seen.add(round(lv))
        cfg = base.pump.cfg
        assert cfg.nu == pytest.approx(nominal.nu * d["nu"])
        assert cfg.omega == pytest.approx(nominal.omega * d["omega"])
        assert base.omega == pytest.approx(cfg.omega)
        np.testing.assert_allclose(base.pump.particles.trap_k, nominal.trap_k * d["trap_k"])
        assert base.pump.P == base.control.nominal["P"]  # not re-calibrated
        assert base.force_bound == pytest.approx(base.control.nominal["force_bound"]
                                                 * d["force_bound"])
        assert base.control_interval == pytest.approx(base.period / 16)
        Y0 = base.pump.initial_positions()
        assert np.all(np.abs(base.pump.particles.Y[:, 1] - Y0[:, 1]) <= 0.5 + 0.02 + 1e-12)
    assert len(seen) > 2
    obs, r, term, trunc, info = env.step(np.ones(6, dtype=np.float32))
    assert np.all(np.isfinite(obs)) and np.isfinite(r)
    np.testing.assert_allclose(base.pump.drive_override, base.force_bound)


def test_batched_randomized_env_equals_single_envs():
    venv = gym.make_vec("PeristalticPump-v1", num_envs=3, randomize=BATCHABLE)
    obs, _ = venv.reset(seed=10)
    singles = [gym.make("PeristalticPump-v1", randomize=BATCHABLE) for _ in range(3)]
    so = np.stack([e.reset(seed=10 + i)[0] for i, e in enumerate(singles)])
    np.testing.assert_array_equal(obs, so)
    rng = np.random.default_rng(1)
    for _ in range(8):
        a = rng.uniform(-1, 1, (3, 6)).astype(np.float32)
        o, r, *_ = venv.step(a)
        sr = [e.step(a[i]) for i, e in enumerate(singles)]
        np.testing.assert_allclose(r, [x[1] for x in sr], rtol=1e-10)
        np.testing.assert_allclose(o, np.stack([x[0] for x in sr]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(venv.unwrapped.randomized["trap_k"],
                               [e.unwrapped.randomized["trap_k"] for e in singles])


def test_vector_reset_info_says_what_each_episode_drew():
    """``info["randomized"]`` of the vector env's reset (and of an autoreset) holds, per key,
    every sub-environment's draws, those of the single env with the same seed."""
    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, randomize=BATCHABLE,
                        max_episode_steps=1)
    _, info = venv.reset(seed=20)
    singles = [gym.make("PeristalticPump-v1", randomize=BATCHABLE) for _ in range(2)]
    drawn = [e.reset(seed=20 + i)[1]["randomized"] for i, e in enumerate(singles)]
    assert info["_randomized"].tolist() == [True, True]
    for k in BATCHABLE:
        np.testing.assert_array_equal(info["randomized"][k], np.stack([d[k] for d in drawn]))
    a = np.zeros(venv.action_space.shape, np.float32)
    _, _, _, trunc, info = venv.step(a)  # the episodes end (one interval)
    assert trunc.all() and "randomized" not in info
    _, _, _, _, info = venv.step(a)  # next-step autoreset: new draws, reported
    assert info["_randomized"].tolist() == [True, True]
    assert not np.array_equal(info["randomized"]["positions"],
                              np.stack([d["positions"] for d in drawn]))


@pytest.mark.parametrize("spec, match", [
    ({"viscosity": (1, 2)}, "unknown"),
    ({"nu": (0.1, 2)}, "lo"),
    ({"trap_k": (2, 1)}, "lo"),
    ({"trap_k": 3}, "pair"),
    ({"positions": -1}, "half-width"),
    ("nu", "dict"),
])
def test_bad_ranges(spec, match):
    with pytest.raises(ValueError, match=match):
        check_randomize(spec)


def test_operator_keys_need_single_envs_and_warm_start_rules():
    with pytest.raises(ValueError, match="vectorization_mode"):
        gym.make_vec("PeristalticPump-v1", num_envs=2, randomize={"nu": (0.5, 2)})
    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, randomize={"nu": (0.5, 2)},
                        vectorization_mode="sync")
    venv.reset(seed=0)
    venv.step(np.zeros((2, 6), dtype=np.float32))
    with pytest.raises(ValueError, match="warm_start"):
        gym.make("PeristalticPump-v1", warm_start=True, randomize={"trap_k": (0.5, 2)})
    gym.make("PeristalticPump-v1", warm_start=True, randomize={"force_bound": (0.5, 2)})
    assert draw(np.random.default_rng(0), {}, 6) == {}


def test_gear_refuses_randomize():
    with pytest.raises(ValueError, match="PeristalticPump-v1"):
        gym.make("GearPump-v1", randomize={"trap_k": (0.5, 2.0)})


def test_snapshot_of_a_randomized_env_carries_its_drawn_conditions():
    """A snapshot of a randomized episode restored into another randomized env (reset with
    another seed, so with another drawn force bound and trap stiffness) continues as the
    original: the next rewards equal to 1e-12, the drawn conditions restored (issue 29: the
    force bound stayed the other env's)."""
    a = gym.make("PeristalticPump-v1", randomize=BATCHABLE).unwrapped
    b = gym.make("PeristalticPump-v1", randomize=BATCHABLE).unwrapped
    a.reset(seed=1)
    b.reset(seed=2)
    assert a.force_bound != pytest.approx(b.force_bound)  # two different draws
    assert a.randomized["trap_k"] != pytest.approx(b.randomized["trap_k"])
    rng = np.random.default_rng(0)
    for _ in range(2):  # past the first interval, where the flux is still small
        a.step(rng.uniform(-1, 1, 6).astype(np.float32))
    b.set_state(a.get_state())
    assert b.force_bound == a.force_bound
    assert b.randomized["trap_k"] == a.randomized["trap_k"]
    np.testing.assert_array_equal(b.randomized["positions"], a.randomized["positions"])
    np.testing.assert_array_equal(b.pump.particles.trap_k, a.pump.particles.trap_k)
    for _ in range(2):
        act = rng.uniform(-1, 1, 6).astype(np.float32)
        ra, rb = a.step(act)[1], b.step(act)[1]
        assert abs(ra - rb) <= 1e-12 * max(abs(ra), 1e-30), (ra, rb)
    np.testing.assert_allclose(b.pump.drive_override, a.pump.drive_override, rtol=1e-12)


def test_snapshot_without_its_conditions_is_refused():
    env = gym.make("PeristalticPump-v1", randomize=BATCHABLE).unwrapped
    env.reset(seed=3)
    snap = env.get_state()
    with pytest.raises(ValueError, match="lacks the keys 'control'"):
        env.set_state({k: v for k, v in snap.items() if k != "control"})
    with pytest.raises(ValueError, match=r"control\.force_bound=-1\.0 must be a number > 0"):
        env.set_state({**snap, "control": {**snap["control"], "force_bound": -1.0}})
    env.set_state(snap)  # the genuine one restores


def test_sb3_batched_vec_env_takes_the_randomized_info_apart():
    """stable-baselines3 over the batched vector env of a randomized task: each
    sub-environment's reset info holds its own draws (the nested ``info["randomized"]`` taken
    apart per key), those of the single env with the same seed; a step runs."""
    pytest.importorskip("stable_baselines3")
    from agents.vec_env import make_batched_vec_env

    vec = make_batched_vec_env("PeristalticPump-v1", 2, seed=20,
                               env_kwargs={"randomize": BATCHABLE, "max_episode_steps": 2})
    vec.reset()
    singles = [gym.make("PeristalticPump-v1", randomize=BATCHABLE) for _ in range(2)]
    for i, (env, info) in enumerate(zip(singles, vec.venv.reset_infos)):  # under VecMonitor
        drawn = env.reset(seed=20 + i)[1]["randomized"]
        assert set(info["randomized"]) == set(BATCHABLE)
        for k in BATCHABLE:
            np.testing.assert_array_equal(info["randomized"][k], drawn[k])
    vec.step(np.zeros((2, *vec.action_space.shape), np.float32))
