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
    state, failed = batch.run(batch.rest(), 3)
    assert not failed.any()
    assert single.p.Y[0, 0] > 4.0 + 1e-3  # driven along x1
    assert np.allclose(state.Y, single.p.Y[None], rtol=0, atol=1e-12)
    rngs = [np.random.default_rng(s) for s in (0, 1)]
    noisy = BatchFCMSimulation(BatchNavierStokes(ops, 1.0, 0.05, 2, scheme="quasi_steady",
                                                 kT=1.0, rngs=rngs),
                               Particles(Y=[[4.0, 4.0, 4.0]], a=1.0), dipole="none",
                               drive=lambda t, Y, V: np.broadcast_to(push, Y.shape))
    state, failed = noisy.run(noisy.rest(), 3)
    assert not failed.any()
    assert np.all(np.isfinite(state.Y)) and not np.allclose(state.Y[0], state.Y[1])


# -- the lobed walls of the gear pump on the torch backend (tests/conftest.py: backend) -------
@pytest.fixture(scope="module")
def gear():
    from micropump_env.pumps.gear import BatchGearPump

    return BatchGearPump(1)


def _channel_points(cfg, n: int, seed: int) -> np.ndarray:
    """Points of the gear channel's bounding box (lobes included), a few outside the fluid."""
    rng = np.random.default_rng(seed)
    top = cfg.yc + cfg.R
    return np.stack([rng.uniform(0, cfg.L1, n), rng.uniform(-top, top, n),
                     rng.uniform(-cfg.W3 / 2, cfg.W3 / 2, n)], axis=1)


@pytest.fixture
def lobed_sims(gear, backend):
    """A numpy FCM simulation and one on ``backend`` of two trapped, touching particle sets
    in the gear channel (a quasi-steady fluid: only the walls and forces are used)."""
    from solvers.fcm import BatchFCMSimulation
    from solvers.sem.thermal_flow import batch_fluid_stepper

    cfg = gear.cfg
    Y0 = gear.target()[0][0]
    rng = np.random.default_rng(3)
    template = Particles(Y=Y0, a=cfg.a, stations=Y0 + rng.normal(0, 0.3, Y0.shape),
                         trap_k=np.linspace(50.0, 80.0, 4), trap_mask=[True, True, False],
                         contact=ContactLaw(F_c=200.0, xi=0.2), bonded=((0, 1),))
    sims = {}
    for bk in ("numpy", "torch"):
        ns = batch_fluid_stepper(gear.ops, 1000.0, gear.dt, 2, scheme="quasi_steady")
        sims[bk] = BatchFCMSimulation(ns, template, dipole="torque")
    sims["torch"].use_backend("torch", dtype=backend["dtype"])
    return sims


@pytest.mark.backends("torch-float64", "torch-float32")
def test_lobed_wall_distance_agrees_with_numpy_and_its_gradient_is_the_normal(gear, lobed_sims,
                                                                               backend):
    """4,000 points: distances and normals to 1e-14 in float64, the gradient to 1e-12 (measured
    8.9e-16, 1.1e-16, 1.1e-16); to the fixture's rtol in float32 (of the largest distance; 7e-7,
    2.4e-7, 2.4e-7)."""
    import torch

    from solvers.backend import to_numpy
    from solvers.fcm.kernels_torch import wall_distance as wall_distance_torch
    from solvers.sem.geometry import wall_distance

    sim = lobed_sims["torch"]
    Y = _channel_points(gear.cfg, 4000, 4)
    Y[:50, :2] = gear.centres[0, :2]  # the lobe centre itself: a zero normal there
    d, nrm = wall_distance(gear.mesh, Y)
    Yt = torch.tensor(Y, dtype=getattr(torch, backend["dtype"]), requires_grad=True)
    dt, nt = wall_distance_torch(Yt, sim._consts["planes"], sim._consts["lobes"])
    assert dt.dtype == Yt.dtype
    float64 = backend["dtype"] == "float64"
    assert np.abs(to_numpy(dt) - d).max() <= (1e-14 if float64 else
                                              backend["rtol"] * np.abs(d).max())
    assert np.abs(to_numpy(nt) - nrm).max() <= (1e-14 if float64 else backend["rtol"])
    assert (d < 0).any() and (d > 1.0).any()  # outside and deep inside the fluid both seen
    # the gradient of the distance is the normal of the nearest wall; at the lobe centre the
    # x3 walls are nearer, and the disc's distance must not spoil the gradient there (NaN)
    (g,) = torch.autograd.grad(dt.sum(), Yt)
    assert np.abs(g.numpy() - nrm).max() <= (1e-12 if float64 else backend["rtol"])


@pytest.mark.backends("torch-float64", "torch-float32")
def test_lobed_walls_and_contact_forces_agree_with_numba(gear, lobed_sims, backend):
    """The simulations' walls and trap + contact forces at positions in the contact range of
    the curved walls (in the lobes and on the flat part) and of each other: torch to 1e-14
    (walls) and 1e-12 (forces) in float64, to the fixture's rtol in float32 (measured 4.4e-7,
    7.9e-8, 4.3e-7)."""
    import torch

    from solvers.backend import to_numpy
    from solvers.fcm.kernels import trap_and_contact_batch
    from solvers.sem.geometry import wall_distance

    cfg = gear.cfg
    a = cfg.a
    Y = np.array([[[cfg.L1 / 2 + 0.3, cfg.yc + cfg.R - a * 1.05, 0.2],  # near a lobe's rim
                   [cfg.L1 / 2 - 1.0, cfg.yc - 0.9, -0.3],  # 0's bonded partner
                   [2.0, -cfg.W2 / 2 + a * 1.1, 0.4],  # near the flat lower wall
                   [2.0 + 2.1 * a, -cfg.W2 / 2 + a * 1.15, cfg.W3 / 2 - a * 1.1]],  # and x3
                  [[cfg.L1 / 2, -cfg.yc - cfg.R + a * 1.02, 0.0],
                   [cfg.L1 / 2 + 2.0 * a * 1.05, -cfg.yc - 0.5, 0.1],
                   [15.0, cfg.W2 / 2 - a * 1.01, -cfg.W3 / 2 + a * 1.05],
                   [15.0 - 2.1 * a, cfg.W2 / 2 - a * 1.2, 0.0]]])
    sn, st = lobed_sims["numpy"], lobed_sims["torch"]
    Yt = torch.tensor(Y, dtype=getattr(torch, backend["dtype"]), requires_grad=True)
    state_n = sn.rest().replace(Y=Y)
    state_t = st.convert(st.rest()).replace(Y=Yt)
    (dn, nn), (dt, nt) = sn.walls(state_n.Y), st.walls(state_t.Y)
    float64 = backend["dtype"] == "float64"
    d_ref, n_ref = wall_distance(gear.mesh, Y.reshape(-1, 3))
    assert np.array_equal(dn.ravel(), d_ref) and np.array_equal(nn.reshape(-1, 3), n_ref)
    assert np.abs(to_numpy(dt) - dn).max() <= (1e-14 if float64 else
                                               backend["rtol"] * np.abs(dn).max())
    assert np.abs(to_numpy(nt) - nn).max() <= (1e-14 if float64 else backend["rtol"])
    assert (dn < a * 1.2).sum() >= 6  # most in the contact range of a wall
    t = np.full(2, 0.1)
    Fn = sn.monopole_forces(state_n, t)
    tp = sn.template
    bonded = np.zeros((4, 4), dtype=bool)
    bonded[0, 1] = bonded[1, 0] = True
    assert np.array_equal(Fn, trap_and_contact_batch(Y, tp.a, state_n.stations,
                                                     state_n.trap_k,
                                                     tp.trap_mask, sn.period, True, 200.0, 0.2,
                                                     bonded, dn, nn))
    Ft = st.monopole_forces(state_t, t)
    assert Ft.dtype == Yt.dtype
    assert float(np.abs(to_numpy(Ft) - Fn).max() / np.abs(Fn).max()) <= (
        1e-12 if float64 else backend["rtol"])
    # wall contacts act: the forces differ from the traps and pair contacts alone
    no_walls = trap_and_contact_batch(Y, tp.a, state_n.stations, state_n.trap_k, tp.trap_mask,
                                      sn.period, True, 200.0, 0.2, bonded,
                                      np.full_like(dn, np.inf), nn)
    assert np.abs(no_walls - Fn).max() > 1.0
    Ft.sum().backward()  # differentiable in the positions through the walls
    assert torch.isfinite(Yt.grad).all()
