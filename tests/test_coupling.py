import numpy as np
import pytest

from solvers.fcm.coupling import FCMSimulation
from solvers.fcm.envelopes import FCM, torque_dipole
from solvers.fcm.forces import ContactLaw, ParticleError, Particles
from solvers.sem.mesh import box_mesh
from solvers.sem.navier_stokes import NavierStokes
from solvers.sem.operators import Operators
from solvers.sem.stokes import StokesSolver


@pytest.fixture(scope="module")
def channel():
    ops = Operators(box_mesh((12.0, 6.0, 4.0), (8, 4, 3), 4))
    return ops, FCM(ops), StokesSolver(ops, 1.0)


def test_mobility_symmetric_and_power_equals_dissipation(channel):
    ops, fcm, stokes = channel
    Y = np.array([[4.0, 0.8, 0.2], [7.5, -0.7, -0.3]])
    env = fcm.envelopes(Y, np.array([1.0, 1.0]))
    M = np.zeros((12, 12))
    for col in range(12):
        F = np.zeros((2, 3))
        T = np.zeros((2, 3))
        (F if col % 6 < 3 else T)[col // 6, col % 3] = 1.0
        u, _ = stokes.solve(fcm.spread(env, F, torque_dipole(T)))
        V = fcm.velocity(env, u)
        Om, _ = fcm.rotation_and_strain(env, u)
        M[:, col] = np.concatenate([V[0], Om[0], V[1], Om[1]])
    assert np.abs(M - M.T).max() < 1e-3 * np.abs(M).max()
    # power in = viscous dissipation nu int |grad u|^2 for a force and torque combination
    F = np.array([[1.0, 0.5, -0.2], [-0.3, 0.2, 0.7]])
    T = np.array([[0.0, 0.4, 1.0], [0.5, 0.0, -0.2]])
    u, _ = stokes.solve(fcm.spread(env, F, torque_dipole(T)))
    V = fcm.velocity(env, u)
    Om, _ = fcm.rotation_and_strain(env, u)
    power = np.sum(F * V) + np.sum(T * Om)
    dissipation = 1.0 * np.sum(u * ops.stiffness(u))
    assert abs(power / dissipation - 1) < 1e-3


def _sim(ops, Y, **kw):
    ns = NavierStokes(ops, 1.0, 0.01)
    return FCMSimulation(ns, Particles(Y=Y, a=1.0, **kw), dipole="torque")


def test_setup_errors_name_the_particle(channel):
    ops = channel[0]
    with pytest.raises(ParticleError, match="particles 0 and 1 overlap"):
        _sim(ops, [[4.0, 0.0, 0.0], [5.5, 0.0, 0.0]])
    with pytest.raises(ParticleError, match="particle 1 .* overlaps a wall"):
        _sim(ops, [[4.0, 0.0, 0.0], [8.0, 2.5, 0.0]])
    with pytest.raises(ParticleError, match="particle 0 .* outside the fluid"):
        _sim(ops, [[4.0, 3.5, 0.0]])
    with pytest.raises(ParticleError, match="particle 0: position"):
        _sim(ops, [[np.nan, 0.0, 0.0]])
    sim = _sim(ops, [[4.0, 0.0, 0.0]], external=np.array([[np.inf, 0, 0]]))
    with pytest.raises(ParticleError, match="particle 0: external force .* NaN or infinite"):
        sim.step()


def test_particle_driven_out_of_the_fluid_stops_with_step(channel):
    ops = channel[0]
    ns = NavierStokes(ops, 1.0, 0.01, scheme="quasi_steady")
    sim = FCMSimulation(ns, Particles(Y=[[4.0, 0.0, 0.0]], a=1.0,
                                      external=np.array([[0.0, 2000.0, 0.0]])), dipole="none")
    with pytest.raises(ParticleError, match="outside the fluid at step"):
        sim.run(50)


def test_contact_force_keeps_particles_apart(channel):
    ops = channel[0]
    ns = NavierStokes(ops, 1.0, 0.01, scheme="quasi_steady")
    push = np.array([[20.0, 0, 0], [-20.0, 0, 0]])
    sim = FCMSimulation(ns, Particles(Y=[[4.0, 0.0, 0.0], [6.3, 0.0, 0.0]], a=1.0,
                                      external=push, contact=ContactLaw(F_c=200.0)),
                        dipole="torque")
    sim.run(40)
    gap = sim.p.Y[1, 0] - sim.p.Y[0, 0]
    assert 2.0 < gap < 2.2


def test_trap_spring_holds_station(channel):
    ops = channel[0]
    ns = NavierStokes(ops, 1.0, 0.05, scheme="quasi_steady")
    p = Particles(Y=[[6.0, 0.0, 0.0]], a=1.0, external=np.array([[25.0, 0, 0]]), trap_k=100.0,
                  trap_mask=[True, False, False])
    sim = FCMSimulation(ns, p, dipole="torque")
    sim.run(80)
    # equilibrium: k dx = F
    assert abs((p.Y[0, 0] - 6.0) * 100.0 / 25.0 - 1) < 1e-2


def test_hold_rotation_restores_against_a_torque(channel):
    """A particle held in x1, x3 (moving in x2) with an external torque: without
    ``hold_rotation`` it spins; with it the restoring torque (the paper's eq. 9) cancels the
    spin."""
    ops = channel[0]
    spins = []
    for hold in (False, True):
        ns = NavierStokes(ops, 1.0, 0.05, scheme="quasi_steady")
        p = Particles(Y=[[6.0, 0.0, 0.0]], a=1.0, torque=np.array([[0.0, 0.0, 8.0]]),
                      hold_mask=[True, False, True], hold_rotation=hold, tau_restore=0.1)
        sim = FCMSimulation(ns, p, dipole="torque")
        sim.run(60)
        spins.append(abs(sim.Omega[0, 2]))
    free, held = spins
    assert free > 0.1  # about T / (8 pi mu a^3) = 0.32 in free space, less near the walls
    assert held < 1e-3 * free
    assert abs(p.T_restore[0, 2] + 8.0) < 0.05


def test_free_particle_settles_at_stokes_velocity(channel):
    ops = channel[0]
    ns = NavierStokes(ops, 1.0, 0.02, scheme="quasi_steady")
    F = np.array([[1.0, 0.0, 0.0]])
    sim = FCMSimulation(ns, Particles(Y=[[4.0, 0.0, 0.0]], a=1.0, external=F), dipole="stresslet")
    sim.run(5)
    assert np.all(np.linalg.norm(sim.E[0]) <= 0.01 * np.linalg.norm(sim.V[0]) + 1e-12)
    assert sim.p.Y[0, 0] > 4.0 and 0.0 < sim.V[0, 0] < 1 / (6 * np.pi)


def _contact_law(law, r, contact):
    """The contact law of ``solvers.fcm.forces`` in plain numpy (the reference)."""
    rc = contact * (1 + law.xi)
    s = np.clip((rc**2 - r**2) / (rc**2 - contact**2), 0.0, None)
    return law.F_c * s**2


def _trap_force(p, period):
    """Trap springs toward the stations, minimum image in periodic directions (numpy)."""
    d = p.Y - p.stations
    for i, L in enumerate(period):
        if L:
            d[:, i] -= L * np.round(d[:, i] / L)
    return -p.trap_k[:, None] * d * p.trap_mask


def test_fused_force_kernel_matches_reference_laws(channel):
    ops = channel[0]
    law = ContactLaw(F_c=50.0)
    Y = np.array([[4.0, 0.0, 0.0], [6.1, 0.3, 0.1], [9.0, 1.4, -0.4], [11.5, -1.0, 0.2]])
    p = Particles(Y=Y, a=1.0, contact=law, trap_k=7.0, trap_mask=[True, False, True],
                  stations=Y + 0.1, bonded=((2, 3),))
    sim = FCMSimulation(NavierStokes(ops, 1.0, 0.01), p, dipole="torque")
    F = sim.monopole_forces(0.0)  # no external force, no penalty: trap + contact
    ref = _trap_force(p, sim.period)
    d = Y[:, None, :] - Y[None, :, :]
    d[..., 0] -= 12.0 * np.round(d[..., 0] / 12.0)
    r = np.linalg.norm(d, axis=2)
    np.fill_diagonal(r, np.inf)
    r[2, 3] = r[3, 2] = np.inf
    ref += np.sum(_contact_law(law, r, 2.0)[:, :, None] * d / r[:, :, None], axis=1)
    from solvers.sem.geometry import wall_distance

    dist, nrm = wall_distance(ops.mesh, Y)
    ref += _contact_law(law, dist, 1.0)[:, None] * nrm
    np.testing.assert_allclose(F, ref, rtol=1e-12, atol=1e-12)
    assert np.abs(F[:2, 0]).max() > 1.0  # the first pair is in contact


def test_wall_free_periodic_box_in_a_batch():
    # a triply periodic box has no walls (infinite wall distance): the batch moves its
    # particles as the single simulation does, with a drive, and with thermal noise
    from solvers.fcm import BatchFCMSimulation
    from solvers.sem import BatchNavierStokes

    ops = Operators(box_mesh((8.0, 8.0, 8.0), (2, 2, 2), 4, periodic=(True, True, True)))
    push = np.array([[50.0, 0.0, 0.0]])
    single = FCMSimulation(NavierStokes(ops, 1.0, 0.05, scheme="quasi_steady"),
                           Particles(Y=[[4.0, 4.0, 4.0]], a=1.0, external=push),
                           dipole="none")
    single.run(3)
    batch = BatchFCMSimulation(BatchNavierStokes(ops, 1.0, 0.05, 2, scheme="quasi_steady"),
                               Particles(Y=[[4.0, 4.0, 4.0]], a=1.0), dipole="none",
                               drive=lambda t, Y, V: np.broadcast_to(push, Y.shape))
    assert not batch.run(3).any()
    assert single.p.Y[0, 0] > 4.0 + 1e-3  # driven along x1
    assert np.allclose(batch.Y, single.p.Y[None], rtol=0, atol=1e-12)
    rngs = [np.random.default_rng(s) for s in (0, 1)]
    noisy = BatchFCMSimulation(BatchNavierStokes(ops, 1.0, 0.05, 2, scheme="quasi_steady",
                                                 kT=1.0, rngs=rngs),
                               Particles(Y=[[4.0, 4.0, 4.0]], a=1.0), dipole="none",
                               drive=lambda t, Y, V: np.broadcast_to(push, Y.shape))
    assert not noisy.run(3).any()
    assert np.all(np.isfinite(noisy.Y)) and not np.allclose(noisy.Y[0], noisy.Y[1])
