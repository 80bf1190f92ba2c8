"""The gear pump on the torch backend: the extruded (curved-mesh) Helmholtz and pressure solves
of the fast diagonalisation (dense per-mode inverses on torch, sparse LU on numpy), the lobed
walls of the FCM particles, and whole gear-pump steps against the numpy backend. Skipped
without torch."""

import numpy as np
import pytest

from micropump_env.pumps.gear import BatchGearPump
from solvers.backend import get_backend, on_backend, to_numpy
from solvers.fcm import BatchFCMSimulation, ContactLaw, Particles
from solvers.fcm.kernels import trap_and_contact_batch
from solvers.sem.fast_diag import (
    ExtrudedHelmholtz,
    ExtrudedPressure,
    helmholtz_solver,
    pressure_solver,
)
from solvers.sem.geometry import wall_distance
from solvers.sem.thermal_flow import batch_fluid_stepper

torch = pytest.importorskip("torch")

STEPS = 4  # fluid steps of the gradient check
ENV_INTERVAL_STEPS = 4  # fluid steps per control interval in the env check (T/128)


@pytest.fixture(scope="module")
def gear():
    return BatchGearPump(1)


def _rel(got, want) -> float:
    return float(np.abs(to_numpy(got) - want).max() / np.abs(want).max())


# -- the extruded fast-diagonalisation solves --------------------------------------------------
@pytest.mark.parametrize("b0", [1.0, 1.5])  # the BDF1 and BDF2 steps of the projection scheme
def test_extruded_helmholtz_agrees_with_numpy(gear, b0):
    ops = gear.ops
    solver = helmholtz_solver(ops, gear.cfg.nu, b0 / gear.dt)
    assert isinstance(solver, ExtrudedHelmholtz)
    F = np.random.default_rng(0).standard_normal((2, 3, *ops.shape_u))
    u = solver.solve(F)
    bk = get_backend("torch")
    assert _rel(on_backend(solver, bk).solve(bk.asarray(F)), u) <= 1e-12
    assert _rel(on_backend(solver, bk).solve(bk.asarray(F[0, 0])), u[0, 0]) <= 1e-12
    f32 = get_backend("torch", dtype="float32")
    u32 = on_backend(solver, f32).solve(f32.asarray(F))
    assert u32.dtype == torch.float32 and _rel(u32, u) <= 1e-5


def test_extruded_pressure_agrees_with_numpy_and_pins_as_numpy(gear):
    ops = gear.ops
    solver = pressure_solver(ops)
    assert isinstance(solver, ExtrudedPressure) and solver.modes.singular.any()
    rng = np.random.default_rng(1)
    g = rng.standard_normal((3, *ops.shape_p))  # the constant mode included
    p = solver.solve(g)
    bk = get_backend("torch")
    assert _rel(on_backend(solver, bk).solve(bk.asarray(g)), p) <= 1e-12
    # the mode solves themselves, the pinned (singular) mode's mean removal and pin included
    rhs = rng.standard_normal((solver.modes.singular.size, solver.modes.n, 4))
    w = solver.modes.solve(rhs)
    wt = on_backend(solver.modes, bk).solve(bk.asarray(rhs))
    k = np.nonzero(solver.modes.singular)[0]
    assert np.all(to_numpy(wt)[k, 0] == 0.0) and np.all(w[k, 0] == 0.0)
    assert _rel(wt, w) <= 1e-12
    assert _rel(wt[k], w[k]) <= 1e-12


@pytest.mark.parametrize("kind", ["helmholtz", "pressure"])
def test_extruded_solves_are_differentiable(gear, kind):
    """gradcheck of a scalar of the solve in four directions of the load, and the gradient
    against a central difference of the numpy solve in another."""
    ops = gear.ops
    if kind == "helmholtz":
        solver, shape = helmholtz_solver(ops, gear.cfg.nu, 1.5 / gear.dt), (2, 3, *ops.shape_u)
    else:
        solver, shape = pressure_solver(ops), (2, *ops.shape_p)
    bk = get_backend("torch")
    st = on_backend(solver, bk)
    rng = np.random.default_rng(2)
    F0, c = rng.standard_normal(shape), rng.standard_normal(shape)
    D = bk.asarray(rng.standard_normal((4, *shape)))
    F0t, ct = bk.asarray(F0), bk.asarray(c)

    def scalar(a):
        return (ct * st.solve(F0t + (a.reshape(-1, *(1,) * len(shape)) * D).sum(0))).sum()

    assert torch.autograd.gradcheck(scalar, (torch.zeros(4, dtype=torch.float64,
                                                         requires_grad=True),))
    Ft = bk.asarray(F0).requires_grad_(True)
    (ct * st.solve(Ft)).sum().backward()
    d = rng.standard_normal(shape)
    h = 1e-3  # linear: the central difference is exact up to round-off
    fd = (np.sum(c * solver.solve(F0 + h * d)) - np.sum(c * solver.solve(F0 - h * d))) / (2 * h)
    assert np.sum(to_numpy(Ft.grad) * d) == pytest.approx(fd, rel=1e-9)


# -- the lobed walls of the FCM particles ------------------------------------------------------
def _channel_points(cfg, n: int, seed: int) -> np.ndarray:
    """Points of the gear channel's bounding box (lobes included), a few outside the fluid."""
    rng = np.random.default_rng(seed)
    top = cfg.yc + cfg.R
    return np.stack([rng.uniform(0, cfg.L1, n), rng.uniform(-top, top, n),
                     rng.uniform(-cfg.W3 / 2, cfg.W3 / 2, n)], axis=1)


@pytest.fixture(scope="module")
def lobed_sims(gear):
    """A numpy and a torch FCM simulation of two trapped, touching particle sets in the gear
    channel (a quasi-steady fluid: only the walls and forces are used)."""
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
    sims["torch"].use_backend("torch")
    return sims


def test_lobed_wall_distance_agrees_with_numpy_and_its_gradient_is_the_normal(gear,
                                                                               lobed_sims):
    from solvers.fcm.kernels_torch import wall_distance as wall_distance_torch

    sim = lobed_sims["torch"]
    Y = _channel_points(gear.cfg, 4000, 4)
    Y[:50, :2] = gear.centres[0, :2]  # the lobe centre itself: a zero normal there
    d, nrm = wall_distance(gear.mesh, Y)
    Yt = torch.tensor(Y, requires_grad=True)
    dt, nt = wall_distance_torch(Yt, sim._consts["planes"], sim._consts["lobes"])
    assert np.abs(to_numpy(dt) - d).max() <= 1e-14
    assert np.abs(to_numpy(nt) - nrm).max() <= 1e-14
    assert (d < 0).any() and (d > 1.0).any()  # outside and deep inside the fluid both seen
    # the gradient of the distance is the normal of the nearest wall; at the lobe centre the
    # x3 walls are nearer, and the disc's distance must not spoil the gradient there (NaN)
    (g,) = torch.autograd.grad(dt.sum(), Yt)
    assert np.abs(g.numpy() - nrm).max() <= 1e-12


def test_lobed_walls_and_contact_forces_agree_with_numba(gear, lobed_sims):
    """The simulations' walls and trap + contact forces at positions in the contact range of
    the curved walls (in the lobes and on the flat part) and of each other."""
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
    sn.Y[:] = Y
    st.Y = torch.tensor(Y, requires_grad=True)
    (dn, nn), (dt, nt) = sn.walls(), st.walls()
    d_ref, n_ref = wall_distance(gear.mesh, Y.reshape(-1, 3))
    assert np.array_equal(dn.ravel(), d_ref) and np.array_equal(nn.reshape(-1, 3), n_ref)
    assert np.abs(to_numpy(dt) - dn).max() <= 1e-14
    assert np.abs(to_numpy(nt) - nn).max() <= 1e-14
    assert (dn < a * 1.2).sum() >= 6  # most in the contact range of a wall
    t = np.full(2, 0.1)
    Fn = sn.monopole_forces(t)
    tp = sn.template
    bonded = np.zeros((4, 4), dtype=bool)
    bonded[0, 1] = bonded[1, 0] = True
    assert np.array_equal(Fn, trap_and_contact_batch(Y, tp.a, sn.stations, sn.trap_k,
                                                     tp.trap_mask, sn.period, True, 200.0, 0.2,
                                                     bonded, dn, nn))
    Ft = st.monopole_forces(t)
    assert _rel(Ft, Fn) <= 1e-12
    # wall contacts act: the forces differ from the traps and pair contacts alone
    no_walls = trap_and_contact_batch(Y, tp.a, sn.stations, sn.trap_k, tp.trap_mask,
                                      sn.period, True, 200.0, 0.2, bonded,
                                      np.full_like(dn, np.inf), nn)
    assert np.abs(no_walls - Fn).max() > 1.0
    Ft.sum().backward()  # differentiable in the positions through the walls
    assert torch.isfinite(st.Y.grad).all()


def test_gear_pump_takes_backend_arguments():
    with pytest.raises(ValueError, match="backend='jax'"):
        BatchGearPump(1, backend="jax")
    with pytest.raises(ValueError, match="numpy backend"):
        BatchGearPump(1, device="cuda")


# -- whole gear-pump steps (the projection scheme on torch) -----------------------------------
def _projection_refused(gear) -> str | None:
    """Why the fluid refuses the torch backend for the gear's projection scheme, or None."""
    ns = batch_fluid_stepper(gear.ops, gear.cfg.nu, gear.dt, 1)
    assert ns.scheme == "projection"
    try:
        ns.use_backend("torch")
    except ValueError as e:
        if "scheme" in str(e):
            return str(e)
        raise
    return None


@pytest.fixture
def projection_on_torch(gear):
    reason = _projection_refused(gear)
    if reason is not None:
        pytest.skip(f"BatchNavierStokes.use_backend refuses the projection scheme: {reason}")


def test_gear_env_on_torch_agrees_with_numpy(gear, projection_on_torch):
    """gym.make("GearPump-v1", backend="torch") steps as the numpy env (positions, fluxes,
    rewards to 1e-10 relative); its return through ``control.step`` is differentiable in the
    actions (the spin rates), against central differences of the numpy env."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    interval = ENV_INTERVAL_STEPS * gear.dt
    envs = {bk: gym.make("GearPump-v1", backend=bk, control_interval=interval).unwrapped
            for bk in ("numpy", "torch")}
    obs = {bk: env.reset(seed=5)[0] for bk, env in envs.items()}
    assert np.array_equal(obs["numpy"], obs["torch"])
    rng = np.random.default_rng(6)
    acts = rng.uniform(-0.9, 0.9, (3, 2))
    for a in acts:
        (on, rn, tn, _, inn), (ot, rt, tt, _, it) = (envs[bk].step(a.astype(np.float32))
                                                     for bk in ("numpy", "torch"))
        assert not tn and not tt
        assert abs(rt - rn) <= 1e-10 * abs(rn)
        assert np.abs(it["positions"] - inn["positions"]).max() <= 1e-10 * np.abs(
            inn["positions"]).max()
        assert np.abs(it["Q"] - inn["Q"]).max() <= 1e-10 * np.abs(inn["Q"]).max()
        assert np.abs(ot - on).max() <= 1e-6  # float32 observations

    def ret(env, A):
        env.reset(seed=5)
        return sum(env.control.step(A[k][None])["reward"][0] for k in range(len(A)))

    At = torch.tensor(acts, requires_grad=True)
    ret(envs["torch"], At).backward()
    d = rng.standard_normal(acts.shape)
    h = 1e-5
    fd = (ret(envs["numpy"], acts + h * d) - ret(envs["numpy"], acts - h * d)) / (2 * h)
    assert np.sum(At.grad.numpy() * d) == pytest.approx(fd, rel=1e-6)


def _volume(backend: str, offset):
    """The pumped volume (sum of Q) over STEPS fluid steps of a gear pump whose drive forces
    have ``offset`` (1, 4, 3) added."""
    pump = BatchGearPump(1, backend=backend)
    law = pump.sim.drive
    pump.sim.drive = lambda t, Y, V: law(t, Y, V) + offset
    total = 0.0
    for _ in range(STEPS):
        assert not pump.step().any()
        total = total + pump.ns.flux().sum()
    return total


def test_gradient_of_the_gear_volume_in_the_drive_forces(gear, projection_on_torch):
    """d(pumped volume)/d(drive forces) by reverse mode against central differences of the
    numpy backend in three random directions: relative error <= 1e-6."""
    rng = np.random.default_rng(7)
    scale = gear.force_scale
    D0 = rng.uniform(-0.2, 0.2, (1, 4, 3)) * scale
    Dt = torch.tensor(D0, requires_grad=True)
    _volume("torch", Dt).backward()
    g = Dt.grad.numpy()
    assert np.isfinite(g).all() and np.abs(g).max() > 0
    for _ in range(3):
        d = rng.standard_normal(D0.shape) * scale
        h = 1e-4
        fd = (_volume("numpy", D0 + h * d) - _volume("numpy", D0 - h * d)) / (2 * h)
        assert np.sum(g * d) == pytest.approx(fd, rel=1e-6)
