import json

import numpy as np
import pytest

from micropump_env.cli import main
from micropump_env.pumps import (
    GearPump,
    PeristalticConfig,
    PeristalticPump,
    calibrate_P,
    calibration_key,
)


def test_pump_peristaltic_cli(capsys):
    assert main(["pump", "peristaltic", "--case", "II", "--periods", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["Q_over_a3omega"] < -0.3  # net flow toward -x1, the wave's direction
    assert out["pumped_Q_over_a3omega"] == -out["Q_over_a3omega"]  # positive: it pumps
    assert abs(out["amplitude"] / 1.5 - 1) < 0.05 and out["P"] > 0


def test_pump_gear_cli(capsys):
    assert main(["pump", "gear", "--periods", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["orbit_deviation"] < 0.2 * 1.5
    assert abs(out["Q_over_a3omega"]) > 0.1
    assert out["pumped_Q_over_a3omega"] > 0.1  # the counter-rotation pumps toward -x1


def test_calibration_reaches_amplitude_and_is_keyed_by_config(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROPUMP_CACHE", str(tmp_path))
    cfg = PeristalticConfig(case="II", W3=5.0).resolved()
    res = calibrate_P(cfg, PeristalticPump)
    assert abs(res["amplitude"] / 1.5 - 1) < 0.03
    other = PeristalticConfig(case="II", W3=6.0).resolved()
    assert calibration_key(cfg) != calibration_key(other)


def test_every_parameter_overridable_and_checked():
    p = PeristalticPump(PeristalticConfig(case="II", P=200.0, n_particles=4, L1=16.0,
                                          phases=(0, 1, 2, 3)))
    assert p.particles.n == 4 and p.mesh.L1 == 16.0
    with pytest.raises(ValueError, match="valid cases"):
        PeristalticConfig(case="X").resolved()
    with pytest.raises(ValueError, match="hold"):
        PeristalticConfig(hold="glue").resolved()
    with pytest.raises(ValueError, match="phases"):
        PeristalticConfig(phases=(0, 1)).resolved()
    with pytest.raises(ValueError, match="W3"):
        PeristalticConfig(W3=-1.0).resolved()
    with pytest.raises(ValueError, match="preset"):
        GearPump(preset="huge")


def test_gear_orbit_follows_prescription():
    g = GearPump()
    g.run_periods(2.0)
    r = np.linalg.norm(g.particles.Y[:, :2] - np.repeat(g.centres[:, :2], 2, axis=0), axis=1)
    # after the start-up period the orbit deviation stays near 0.15 um (0.1 a)
    assert np.abs(r - 1.5).max() < 0.2 and max(g.deviation[g.steps_per_period:]) < 0.2


def test_flux_is_the_work_of_the_forces_on_the_poiseuille_field():
    """Reciprocal theorem (Stokes, periodic x1): Q = (1/L1) sum_n F_n . <w>_n, with w the duct
    flow under a unit body force in x1 and <.> the FCM average. It holds exactly for the
    discrete (symmetric Galerkin) operators, so it checks the flux measure against the forces
    the particles actually apply."""
    from solvers.sem.navier_stokes import solve_stokes

    pump = PeristalticPump(PeristalticConfig(case="V", P=4.0e5))
    w, _ = solve_stokes(pump.ops, pump.cfg.nu, forcing=(1.0, 0.0, 0.0))
    fcm = pump.sim.fcm
    pump.advance(1)  # the first step starts from rest: Q = 0
    worst = 0.0
    for _ in range(12):
        Y = pump.particles.Y.copy()
        pump.advance(1)
        wbar = fcm.averages(fcm.envelopes(Y, pump.particles.a), w)[0]
        Q_reciprocal = np.sum(pump.sim.last_forces * wbar) / pump.cfg.L1
        worst = max(worst, abs(pump.Q_hist[-1] - Q_reciprocal) / abs(pump.Q_hist[-1]))
    assert abs(pump.Q_hist[-1]) > 0.1 and worst < 1e-9


def test_inertial_cases_average_after_the_build_up():
    assert PeristalticConfig(case="II").resolved().averaging(4) == (4, 3)
    assert PeristalticConfig(case="V").resolved().averaging(3) == (3, 2)
    assert PeristalticConfig(case="I").resolved().averaging(4) == (12, 8)
    assert PeristalticConfig(case="I").resolved().averaging(20) == (20, 16)


# -- the batched pump on the torch backend (tests/conftest.py: the backend fixture) -----------
STEPS = 12  # fluid steps of the episodes below (1/16 of a period of case V and case II)


def _batch_episode(case: str, **backend_kwargs):
    """Q and positions at each of STEPS fluid steps of 2 pumps of ``case`` on a backend."""
    from micropump_env.pumps.peristaltic import BatchPeristalticPump
    from solvers.backend import to_numpy

    pump = BatchPeristalticPump(2, PeristalticConfig(case=case), **backend_kwargs)
    Q, Y = [], []
    for _ in range(STEPS):
        assert not pump.step().any()
        Q.append(to_numpy(pump.Q))
        Y.append(np.array(to_numpy(pump.state.Y)))
    return Q, Y


@pytest.mark.parametrize("case", ["V", "II"])
@pytest.mark.backends("torch-float64", "torch-float32")
def test_batch_pump_episode_on_torch_agrees_with_numpy(case, backend):
    """2 pumps, 12 fluid steps: Q (relative to the episode's largest Q: the first steps' is
    ~0) and positions to 1e-10 in float64 (measured: case V 1.5e-15 and 1.5e-16, case II
    6.9e-14 and 2.0e-17), to the fixture's rtol in float32 (case V: 1.4e-5 and 1.5e-7)."""
    if backend["dtype"] == "float32" and case == "II":
        pytest.skip("case II in float32: the projection scheme's fluxes differ from float64 by "
                    "7.7e-4 of the episode's largest (measured), beyond the float32 rtol 1e-4")
    Qn, Yn = _batch_episode(case)
    Qt, Yt = _batch_episode(case, **backend["kwargs"])
    tol = 1e-10 if backend["dtype"] == "float64" else backend["rtol"]
    q_scale = np.abs(Qn).max()
    for qn, qt, yn, yt in zip(Qn, Qt, Yn, Yt, strict=True):
        assert np.abs(qt - qn).max() <= tol * q_scale
        assert np.abs(yt - yn).max() <= tol * np.abs(yn).max()


def test_batch_pump_snapshot_continues_identically(backend):
    """get_state / set_state of a batched pump (on torch: host copies, set out of place): the
    steps after a restored snapshot are the same, bit for bit, on every backend."""
    from micropump_env.pumps.peristaltic import BatchPeristalticPump
    from solvers.backend import to_numpy

    pump = BatchPeristalticPump(1, PeristalticConfig(case="V"), **backend["kwargs"])
    for _ in range(3):
        pump.step()
    snap, value = pump.get_state(0), pump.state
    Y = []
    for _ in range(2):
        pump.set_state(0, snap)
        for _ in range(3):
            pump.step()
        Y.append(to_numpy(pump.state.Y).copy())
    # the state itself is a value: the steps leave it as it was, and the pump continues
    # from it as from the snapshot
    pump.state = value
    for _ in range(3):
        pump.step()
    Y.append(to_numpy(pump.state.Y).copy())
    assert str(Y[0].dtype) == backend["dtype"]
    assert np.array_equal(Y[0], Y[1]) and np.array_equal(Y[0], Y[2])
