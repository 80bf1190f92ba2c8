"""Every rung of the difficulty ladder is a different task: the same actions and reset seed
give different returns on any two rungs; the paper's case IV, which repeats case V, is off
the ladder (deprecated) and is shown to repeat it."""

import itertools

import gymnasium as gym
import numpy as np
import pytest

import micropump_env
from micropump_env.pumps import PERISTALTIC_CASES

# a cheap resolution: spectral order 2 (tests/conftest.py TINY_ENV_KWARGS) and 64 fluid steps a
# period on every rung (the quasi-steady and inertial factors do not apply to a given
# steps_per_period): an interval is 4 fluid steps everywhere (at 32, random actions under the
# randomized force bound of case V push a particle out of the channel in one step)
TINY = {"N": 2, "steps_per_period": 64}
P_CASE_II = 306.3  # um^4/s^2: the drive calibrated at this resolution in case II (conftest)
STEPS = 8  # control intervals played (half a period)
SEED = 5
DISTINCT = 1e-3  # the smallest relative difference of two rungs' returns that counts


def drive_amplitude(case: str) -> float:
    """P for ``case``: case II's, scaled with nu omega as the calibration scales it (the drag
    of the same motion; exact in quasi-steady Stokes flow, where the reduced preset's
    calibrated drives of cases IV and V are 6.000000000000041 apart, omega's ratio)."""
    c, ii = PERISTALTIC_CASES[case], PERISTALTIC_CASES["II"]
    return P_CASE_II * (c["nu"] * c["omega"]) / (ii["nu"] * ii["omega"])


def play(env_id: str) -> tuple[np.ndarray, np.ndarray]:
    """(rewards, observations) of ``STEPS`` intervals of seeded random actions."""
    case = gym.spec(env_id).kwargs["case"]
    env = gym.make(env_id, P=drive_amplitude(case), **TINY)
    try:
        actions = np.random.default_rng(0).uniform(-1, 1, (STEPS, *env.action_space.shape))
        obs, _ = env.reset(seed=SEED)
        rewards, seen = [], [obs]
        for a in actions.astype(np.float32):
            obs, r, terminated, truncated, _ = env.step(a)
            assert not terminated, env_id
            rewards.append(r)
            seen.append(obs)
    finally:
        env.close()
    return np.array(rewards), np.array(seen, dtype=float)


@pytest.fixture(scope="module")
def ladder() -> dict:
    ids = [micropump_env.BASE_ID, *micropump_env.VARIANTS]
    return {i: play(i) for i in ids}


def test_every_two_rungs_differ(ladder):
    returns = {i: float(r.sum()) for i, (r, _) in ladder.items()}
    assert all(np.isfinite(v) and v != 0.0 for v in returns.values()), returns
    for a, b in itertools.combinations(returns, 2):
        gap = abs(returns[a] - returns[b]) / max(abs(returns[a]), abs(returns[b]))
        assert gap > DISTINCT, (a, b, returns[a], returns[b])


def test_case_iv_repeats_case_v_and_is_off_the_ladder(ladder):
    """Why case IV is not a rung: with its drive, traps and contacts in proportion to
    nu omega, the quasi-steady Stokes flow of case IV is case V's with time stretched 6-fold,
    so in the observation's and the reward's units they are one task."""
    assert micropump_env.registration.CASE_IV_ID not in micropump_env.VARIANTS
    with pytest.warns(micropump_env.DeprecatedTaskWarning, match="PeristalticPumpCaseV-v0"):
        rewards, obs = play(micropump_env.registration.CASE_IV_ID)
    rewards_v, obs_v = ladder["PeristalticPumpCaseV-v0"]
    assert np.allclose(rewards, rewards_v, rtol=1e-9, atol=1e-12)
    assert np.allclose(obs, obs_v, rtol=1e-5, atol=1e-6)  # float32 observations
