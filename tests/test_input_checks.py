"""Every bad input a clear error naming the parameter and its allowed range: pump
configurations and array backends, env actions and snapshots, the drive objective's horizon,
pool workers that outlive their parent, an unreachable Dask scheduler."""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import micropump_env  # noqa: F401
from agents.evaluators import DriveObjective, PoolEvaluator
from micropump_env.cli import main
from micropump_env.pumps import GearPump, PeristalticConfig

ROOT = Path(__file__).resolve().parents[1]
P = 376.6  # a drive amplitude given explicitly: no calibration


# -- 1. pump configurations ------------------------------------------------------------------
PERISTALTIC_BAD = [
    ({"P": -376.0}, r"P=-376\.0: the drive amplitude must be a finite number > 0 \(um\^4/s\^2\)"
                    r", or None \(calibrated for the amplitude A"),
    ({"P": float("nan")}, r"P=nan: the drive amplitude must be a finite number > 0"),
    ({"P": float("inf")}, r"P=inf: the drive amplitude must be a finite number > 0"),
    ({"P": 0.0}, r"P=0\.0: the drive amplitude must be a finite number > 0"),
    ({"trap_k": -1.0}, r"trap_k=-1\.0: the trap stiffness must be a finite number >= 0"),
    ({"trap_k": float("inf")}, r"trap_k=inf: the trap stiffness must be a finite number >= 0"),
    ({"contact_force": float("nan")},
     r"contact_force=nan: the contact force must be a finite number >= 0 \(um\^4/s\^2\)"),
    ({"contact_force": -2.0}, r"contact_force=-2\.0: the contact force must be a finite number"),
    ({"steps_per_period": 0}, r"steps_per_period=0: .* must be an integer >= 1"),
    ({"steps_per_period": 1.5}, r"steps_per_period=1\.5: .* must be an integer >= 1"),
    ({"elements": (12, 3)}, r"elements=\(12, 3\): must be three integers >= 1"),
    ({"elements": (12, 3, 0)}, r"elements=\(12, 3, 0\): must be three integers >= 1"),
    ({"elements": (12.5, 3, 2)}, r"elements=\(12\.5, 3, 2\): must be three integers >= 1"),
    ({"N": 1}, r"N=1: the polynomial order must be an integer >= 2"),
    ({"N": 4.5}, r"N=4\.5: the polynomial order must be an integer >= 2"),
    ({"scheme": "euler"},
     r"scheme='euler': unknown; must be one of projection, coupled, quasi_steady"),
    ({"dipole": "quadrupole"}, r"dipole='quadrupole': unknown; must be one of none, torque, "
                               r"stresslet"),
]


@pytest.mark.parametrize("kw,match", PERISTALTIC_BAD)
def test_peristaltic_config_refuses_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        PeristalticConfig(**kw).resolved()


@pytest.mark.parametrize("kw,match", [
    ({"P": -376.0}, r"P=-376\.0: the drive amplitude must be a finite number > 0"),
    ({"trap_k": -1.0, "P": P}, r"trap_k=-1\.0: the trap stiffness must be a finite number"),
    ({"steps_per_period": 0, "P": P}, r"steps_per_period=0: .* must be an integer >= 1"),
])
def test_peristaltic_env_refuses_the_same_values(kw, match):
    with pytest.raises(ValueError, match=match):
        gym.make("PeristalticPump-v1", **kw)


def test_cli_refuses_a_negative_drive_amplitude(capsys):
    assert main(["pump", "peristaltic", "--P", "-376"]) == 2
    err = capsys.readouterr().err
    assert "--P -376.0: the drive amplitude must be a finite number > 0 (um^4/s^2)" in err


@pytest.mark.parametrize("kw,match", [
    ({"steps_per_period": 0}, r"steps_per_period=0: .* must be an integer >= 1"),
    ({"steps_per_period": 2.5}, r"steps_per_period=2\.5: .* must be an integer >= 1"),
    ({"N": 2.5}, r"N=2\.5: the polynomial order must be an integer >= 2"),
    ({"spring": -1.0}, r"spring=-1\.0: the orbit-tracking spring must be a finite number >= 0"),
    ({"spring": float("nan")}, r"spring=nan: the orbit-tracking spring must be a finite"),
    ({"phase_offset": float("nan")}, r"phase_offset=nan: .* must be a finite number \(rad\)"),
    ({"directions": (1.0,)}, r"directions=\(1\.0,\): must be two finite numbers"),
    ({"directions": (1.0, float("inf"))}, r"directions=\(1\.0, inf\): must be two finite"),
    ({"dipole": "quadrupole"}, r"dipole='quadrupole': unknown; must be one of none, torque"),
])
def test_gear_config_refuses_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        GearPump(**kw)


def test_gear_pump_takes_backend_arguments():
    from micropump_env.pumps.gear import BatchGearPump

    with pytest.raises(ValueError, match="backend='jax'"):
        BatchGearPump(1, backend="jax")
    with pytest.raises(ValueError, match="numpy backend"):
        BatchGearPump(1, device="cuda")


def test_backend_arguments_are_checked():
    torch = pytest.importorskip("torch")
    from solvers.backend import get_backend

    with pytest.raises(ValueError, match="backend='jax'"):
        get_backend("jax")
    with pytest.raises(ValueError, match="dtype='float16'"):
        get_backend("torch", dtype="float16")
    with pytest.raises(ValueError, match="device='cuda'.*numpy backend"):
        get_backend("numpy", device="cuda")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            get_backend("torch", device="cuda")


# -- 2. env actions and snapshots ------------------------------------------------------------
@pytest.fixture(scope="module")
def env():
    e = gym.make("PeristalticPump-v1", P=P)
    yield e
    e.close()


@pytest.mark.parametrize("action,match", [
    (np.zeros((6, 1)), r"action of shape \(6, 1\): expected real numbers of shape \(6,\), one "
                       r"per channel, in \[-1, 1\]"),
    (np.zeros(5), r"action of shape \(5,\): expected real numbers of shape \(6,\)"),
    (np.zeros(6, dtype=complex), r"dtype complex128 is not allowed; expected real numbers of "
                                 r"shape \(6,\)"),
    (np.array(["0.1"] * 6), r"dtype <U3 is not allowed; expected real numbers"),
    (np.array([0.1] * 6, dtype=object), r"dtype object is not allowed; expected real"),
])
def test_actions_of_wrong_shape_or_dtype_are_refused(env, action, match):
    env.reset(seed=0)
    t0 = env.unwrapped.pump.t
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert env.unwrapped.pump.t == t0


def test_bool_and_integer_actions_are_accepted(env):
    env.reset(seed=0)
    env.step(np.zeros(6, dtype=np.int64))
    _, _, _, _, info = env.step(np.ones(6, dtype=bool))
    assert info["clipped_actions"] == 0 and np.all(np.isfinite(info["Q"]))


def _unchanged(env, before):
    u = env.unwrapped
    assert u.pump.t == before["t"]
    np.testing.assert_array_equal(u.pump.particles.Y, before["Y"])
    assert u.np_random.bit_generator.state == before["rng"]


def _mark(env):
    u = env.unwrapped
    return {"t": u.pump.t, "Y": u.pump.particles.Y.copy(),
            "rng": u.np_random.bit_generator.state}


def test_snapshot_of_another_configuration_is_refused(env):
    other = gym.make("PeristalticPump-v1", P=P, nu=2.0)
    other.reset(seed=3)
    other.step(np.zeros(6))
    snap = other.unwrapped.get_state()
    env.reset(seed=0)
    before = _mark(env)
    with pytest.raises(ValueError, match=r"snapshot of another configuration: config\.cfg\.nu "
                                         r"is 2\.0 in the snapshot but 1\.0 in this env"):
        env.unwrapped.set_state(snap)
    _unchanged(env, before)


def test_snapshot_of_another_pump_or_control_interval_is_refused(env):
    gear = gym.make("GearPump-v1")
    gear.reset(seed=0)
    with pytest.raises(ValueError, match=r"config\.pump is 'GearPump' in the snapshot but "
                                         r"'PeristalticPump' in this env"):
        env.unwrapped.set_state(gear.unwrapped.get_state())
    slow = gym.make("PeristalticPump-v1", P=P, control_interval=env.unwrapped.period / 8)
    slow.reset(seed=0)
    with pytest.raises(ValueError, match=r"config\.n_sub is 24 in the snapshot but 12 in this"):
        env.unwrapped.set_state(slow.unwrapped.get_state())
    env.reset(seed=0)
    snap = env.unwrapped.get_state()
    snap["config"]["mesh"] = "0" * 40
    with pytest.raises(ValueError, match=r"config\.mesh is '0000000000"):
        env.unwrapped.set_state(snap)


def test_malformed_snapshot_is_refused_before_anything_changes(env):
    env.reset(seed=0)
    env.step(np.zeros(6))
    snap = env.unwrapped.get_state()
    env.reset(seed=5)
    before = _mark(env)
    with pytest.raises(ValueError, match=r"snapshot: must be the dict returned by "
                                         r"PumpEnv\.get_state, got list"):
        env.unwrapped.set_state([snap])
    no_rng = {k: v for k, v in snap.items() if k != "np_random"}
    with pytest.raises(ValueError, match=r"snapshot: lacks the keys 'np_random'"):
        env.unwrapped.set_state(no_rng)
    bad_rng = {**snap, "np_random": {"bit_generator": "MT19937", "state": {}}}
    with pytest.raises(ValueError, match=r"snapshot: np_random is not the state of a PCG64"):
        env.unwrapped.set_state(bad_rng)
    _unchanged(env, before)
    env.unwrapped.set_state(snap)  # the genuine one still restores
    assert env.unwrapped.pump.t == snap["pump"]["sim"].fluid.t


# -- 3. evaluators ---------------------------------------------------------------------------
def test_drive_objective_runs_every_period_past_the_registered_horizon(monkeypatch):
    truncated = []
    step = gym.wrappers.TimeLimit.step

    def spy(self, action):
        out = step(self, action)
        truncated.append(out[3])
        return out

    monkeypatch.setattr(gym.wrappers.TimeLimit, "step", spy)
    obj = DriveObjective(env_kwargs={"P": P}, periods=5)
    ep = obj.episode(obj.baseline())
    assert ep["ok"] and ep["steps_per_period"] == 16
    assert len(ep["rewards"]) == 5 * 16 > 64  # more than the registered max_episode_steps
    assert len(truncated) == 80 and not any(truncated[:-1])  # no step past the horizon


WORKER_SCRIPT = """
import os, sys, time
sys.path.insert(0, {root!r})
from agents.evaluators import PoolEvaluator


def pid(_):
    time.sleep(0.3)
    return os.getpid()


if __name__ == "__main__":
    ev = PoolEvaluator(2)
    print(" ".join(map(str, sorted(set(ev.map(pid, range(6)))))), flush=True)
    time.sleep(120)
"""


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, exited but not yet reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    except OSError:  # no /proc
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True


def test_pool_workers_exit_when_the_parent_is_killed(tmp_path):
    script = tmp_path / "pool_parent.py"
    script.write_text(textwrap.dedent(WORKER_SCRIPT.format(root=str(ROOT))))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(60)
    pids = [int(p) for p in line[0].split()] if line else []
    try:
        assert pids and all(_alive(p) for p in pids), f"no live workers reported: {line}"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [p for p in pids if _alive(p)]
        assert not left, f"pool workers {left} outlived their killed parent"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in pids:  # the test's own grandchildren, if they survived
            if _alive(p):
                os.kill(p, signal.SIGKILL)


def test_pool_evaluator_still_maps():
    ev = PoolEvaluator(2)
    try:
        assert ev.map(abs, [-1, 2, -3]) == [1, 2, 3]
    finally:
        ev.close()


def test_unreachable_dask_scheduler_is_a_quick_clear_error():
    pytest.importorskip("distributed")
    from agents.evaluators import SCHEDULER_TIMEOUT_SECONDS, make_evaluator

    t0 = time.monotonic()
    with pytest.raises(ValueError, match=r"scheduler='tcp://127\.0\.0\.1:1': the Dask scheduler "
                                         r"at tcp://127\.0\.0\.1:1 could not be reached within "
                                         r"5 s"):
        make_evaluator("dask", scheduler="tcp://127.0.0.1:1")
    assert time.monotonic() - t0 < 3 * SCHEDULER_TIMEOUT_SECONDS


def test_mean_Q_refuses_zero_periods_and_more_than_were_run():
    from micropump_env.pumps import PeristalticConfig, PeristalticPump

    pump = PeristalticPump(PeristalticConfig(case="II", P=376.6))
    pump.advance(pump.steps_per_period // 2)  # half a period
    with pytest.raises(ValueError, match="last_periods=0: must be an integer >= 1"):
        pump.mean_Q(0)
    with pytest.raises(ValueError, match="needs 192 flux samples, the pump has 96"):
        pump.mean_Q(1)
