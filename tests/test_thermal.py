"""Thermal fluctuations: the random stress has the covariance of the viscous operator, the
particle velocities that of the FCM mobility, a free particle diffuses with kT M and stays
uniform between walls only with the Ito drift, each discrete mode holds kT, no drive gives no
mean flux; seeded, and kT = 0 unchanged. Statistical tests use fixed seeds and bounds of three
standard errors (or p-values), each able to fail (the drift-free run shows it)."""

import numpy as np
import pytest

from solvers import thermal
from solvers.fcm import FCMSimulation, Particles
from solvers.sem import NavierStokes, Operators, box_mesh, lobed_mesh
from solvers.sem.fluctuations import StochasticStress, check_kT


@pytest.mark.parametrize("mesh", [
    box_mesh((24, 6, 4), (12, 3, 2), 4),
    box_mesh((4, 4, 4), (2, 2, 2), 4, periodic=(True, True, True)),
    lobed_mesh(N=4),
], ids=["duct", "periodic", "lobed"])
def test_random_stress_covariance_is_the_viscous_stiffness(mesh):
    # cov(G^T xi) = G^T G: |G u|^2 = u^T A u for every u, and load is the adjoint of gradient
    ops = Operators(mesh)
    s = StochasticStress(ops)
    rng = np.random.default_rng(0)
    for _ in range(3):
        u = rng.standard_normal((3, *ops.shape_u))
        gxy, gz = s.gradient(u)
        assert np.sum(gxy**2) + np.sum(gz**2) == pytest.approx(np.sum(u * ops.stiffness(u)),
                                                              rel=1e-12)
        xy, z = rng.standard_normal((1, *s.shape_xy)), rng.standard_normal((1, *s.shape_z))
        assert np.sum(s.load(xy, z)[0] * u) == pytest.approx(
            np.sum(gxy * xy[0]) + np.sum(gz * z[0]), rel=1e-12)
        if s.tensor:  # box meshes: the Kronecker form that sample() draws
            g = s.gradient_tensor(u)
            assert sum(np.sum(x**2) for x in g) == pytest.approx(
                np.sum(u * ops.stiffness(u)), rel=1e-12)
            xi = [rng.standard_normal((3, *sh)) for sh in s.tensor_shapes]
            assert np.sum(s.load_tensor(xi)[0] * u) == pytest.approx(
                sum(np.sum(a * b) for a, b in zip(xi, g)), rel=1e-12)
    assert s.tensor == (ops.tensor is not None)


def test_velocity_covariance_is_the_fcm_mobility():
    r = thermal.mobility_covariance(samples=1500, seed=0)
    assert r["sampling_error"] < 0.1
    assert r["rel_error"] < 2.0 * r["sampling_error"]
    assert r["symmetry_error"] < 1e-12


def test_free_particle_in_a_periodic_box_diffuses_with_kT_times_the_mobility():
    r = thermal.periodic_diffusion(steps=1500, seed=1, positions=4)
    assert abs(r["z"]) < 3.0
    assert r["mobility_spread"] < 0.02  # the discrete lattice is nearly translation invariant
    assert r["D"] < r["stokes_einstein_D"]  # the periodic images slow it (Hasimoto)


def test_each_divergence_free_mode_holds_kT():
    r = thermal.equipartition(steps=2000, seed=3)
    assert abs(r["ratio"] - 1) < 3 * r["ratio_se"]
    r2 = thermal.equipartition(steps=2000, seed=4, order=2, dt=0.1)
    assert abs(r2["ratio"] - 1) < 3 * r2["ratio_se"]


def test_kT_zero_draws_nothing_and_bad_kT_is_refused():
    ops = Operators(box_mesh((4, 4, 4), (2, 2, 2), 3))
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    ns = NavierStokes(ops, 1.0, 0.1, kT=0.0, rng=rng, forcing=(1.0, 0, 0))
    ref = NavierStokes(ops, 1.0, 0.1, forcing=(1.0, 0, 0))
    for _ in range(3):
        assert np.array_equal(ns.step(), ref.step())
    assert rng.bit_generator.state == state
    for bad in (-1.0, float("nan"), float("inf"), "hot", True):
        with pytest.raises(ValueError, match="kT="):
            check_kT(bad)
    with pytest.raises(ValueError, match="stresslet"):
        FCMSimulation(NavierStokes(ops, 1.0, 0.1, kT=1.0), Particles(Y=[[2.0, 0, 0]], a=0.5),
                      dipole="stresslet")


def test_same_seed_same_brownian_trajectory():
    ops = Operators(box_mesh((4, 4, 4), (2, 2, 2), 3, periodic=(True, True, True)))

    def run(seed):
        ns = NavierStokes(ops, 1.0, 0.5, scheme="quasi_steady", kT=1.0,
                          rng=np.random.default_rng(seed))
        sim = FCMSimulation(ns, Particles(Y=[[1.0, 0.2, 0.1]], a=0.6), dipole="torque")
        for _ in range(5):
            sim.step()
        return sim.p.Y.copy()

    assert np.array_equal(run(7), run(7))
    assert not np.allclose(run(7), run(8))


# -- pumps and environments (drive amplitudes given: no calibration waits) ------------------
CASE_V = {"case": "V", "P": 4.17e5}
CASE_II = {"case": "II", "P": 376.6}


@pytest.mark.parametrize("env_id, kw, steps", [
    ("PeristalticPump-v1", {**CASE_V, "peclet": 30.0}, 6),  # Brownian midpoint scheme
    ("PeristalticPump-v1", {**CASE_II, "peclet": 30.0}, 4),  # linearized fluctuating NS
    ("GearPump-v1", {"peclet": 100.0}, 1),
], ids=["V", "II", "gear"])
def test_thermal_vector_env_agrees_with_single_envs(env_id, kw, steps):
    import gymnasium as gym

    import micropump_env  # noqa: F401

    B, seed = 2, 5
    venv = gym.make_vec(env_id, num_envs=B, **kw)
    singles = [gym.make(env_id, **kw) for _ in range(B)]
    venv.reset(seed=seed)
    for i, e in enumerate(singles):
        e.reset(seed=seed + i)
    rng = np.random.default_rng(0)
    rew_b, rew_s = [], []
    for _ in range(steps):
        a = rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
        _, rb, tb, _, _ = venv.step(a)
        res = [e.step(a[i]) for i, e in enumerate(singles)]
        assert not tb.any() and not any(r[2] for r in res)
        rew_b.append(rb)
        rew_s.append([r[1] for r in res])
    rew_b, rew_s = np.array(rew_b), np.array(rew_s)
    assert np.abs(rew_b - rew_s).max() <= 1e-10 * np.abs(rew_s).max()
    assert singles[0].unwrapped.pump.peclet == pytest.approx(kw["peclet"])


def test_thermal_env_is_seeded_and_snapshots_continue_identically():
    import gymnasium as gym

    import micropump_env  # noqa: F401

    env = gym.make("PeristalticPump-v1", **CASE_V, peclet=30.0)
    a = np.full(6, 0.3, dtype=np.float32)

    def run(seed):
        env.reset(seed=seed)
        return np.concatenate([env.step(a)[0] for _ in range(2)])

    assert np.array_equal(run(3), run(3))
    assert not np.allclose(run(3), run(4))
    env.reset(seed=9)
    env.step(a)
    snap = env.unwrapped.get_state()
    first = [env.step(a)[0] for _ in range(2)]
    env.unwrapped.set_state(snap)
    again = [env.step(a)[0] for _ in range(2)]
    assert all(np.array_equal(x, y) for x, y in zip(first, again))


def test_no_drive_gives_no_mean_flux():
    from micropump_env.pumps import PeristalticPump

    pump = PeristalticPump(**CASE_V, peclet=30.0)
    pump.rng = np.random.default_rng(11)
    pump.reset()
    pump.drive_override = np.zeros(6)
    Q = pump.advance(400) / pump.a3omega
    blocks = Q.reshape(20, -1).mean(axis=1)  # batch means: the flux noise is white
    se = blocks.std(ddof=1) / np.sqrt(blocks.size)
    assert Q.std() > 0.05  # the noise is there
    assert abs(Q.mean()) < 3 * se


def test_thermal_configuration_is_checked():
    from micropump_env.pumps import PeristalticConfig

    for kw, match in (({"kT": -1.0}, "kT="), ({"kT": float("nan")}, "kT="),
                      ({"peclet": 0.0}, "peclet="), ({"peclet": -3.0}, "peclet="),
                      ({"kT": 1.0, "peclet": 30.0}, "give one of them")):
        with pytest.raises(ValueError, match=match):
            PeristalticConfig(**kw).resolved()
    with pytest.raises(ValueError, match="stresslet"):
        from micropump_env.pumps import PeristalticPump

        PeristalticPump(**CASE_V, peclet=30.0, dipole="stresslet")


@pytest.mark.slow
def test_cli_validate_thermal_and_units(capsys):
    import json

    from micropump_env.cli import main

    assert main(["thermal", "units", "--case", "V", "--json"]) == 0
    units = json.loads(capsys.readouterr().out)
    assert 100 < units["peclet"] < 250  # water, 300 K: the calibrated case-V drive
    assert units["kT"] == pytest.approx(units["P"] * 1.5 / units["peclet"])
    assert main(["validate", "thermal", "--quick", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out["diffusion_z"]) < 3
    assert out["mobility_covariance_rel_error"] < 0.15
    # between walls: uniform with the Ito drift, piled up at the walls without it. The quick
    # run's 1,200 correlated samples are too few for the omnibus chi-squared to reject the
    # drift-free run reliably (seeds 2-13: p from 2e-10 to 0.16; seed 2 gives 7e-6 with two BLAS
    # threads and 3e-3 with one), so the pile-up is asserted on the wall
    # bins' share, paired on the same noise (excess 0.012-0.087 over those seeds); the full
    # run's p = 6e-24 is in docs/thermal.md
    assert out["wall_uniformity_p"] > 0.01
    near_uniform = out["wall_uniformity"]["near_wall_fraction_uniform"]
    near_nodrift = out["wall_uniformity_without_drift"]["near_wall_fraction"]
    assert near_nodrift > out["wall_uniformity"]["near_wall_fraction"]
    assert near_nodrift > near_uniform


def test_cli_thermal_flux_and_cmaes_env_kwargs(tmp_path, capsys):
    import json

    from micropump_env.cli import main

    out = tmp_path / "flux.json"
    assert main(["thermal", "flux", "--case", "V", "--peclet", "inf", "30", "--seeds", "2",
                 "--periods", "2", "--out", str(out), "--plot", str(tmp_path / "q.png")]) == 0
    res = json.loads(out.read_text())
    rows = {(r["peclet"], r["drive"]): r for r in res["rows"]}
    assert set(rows) == {(None, "wave"), (30.0, "wave")}
    assert rows[(None, "wave")]["mean"] > 0.5  # the paper's wave pumps
    assert rows[(30.0, "wave")]["n"] == 2 and rows[(30.0, "wave")]["se"] > 0
    assert res["command"].startswith("micropump thermal flux --case V --peclet inf 30")
    assert (tmp_path / "q.png").stat().st_size > 0
    capsys.readouterr()
    assert main(["thermal", "flux", "--peclet", "0"]) == 2
    assert main(["thermal", "flux", "--drive", "x=missing.json"]) == 2
    run = tmp_path / "c"
    assert main(["optimize", "cmaes", "--env-kwargs", json.dumps({**CASE_V, "peclet": 30.0}),
                 "--budget", "2", "--popsize", "2", "--periods", "2", "--out", str(run),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["evaluations"] == 2
    with open(run / "log.json") as f:
        assert len(json.load(f)) == 2


def test_thermal_pump_snapshot_without_its_fluctuating_part_is_refused():
    from micropump_env.pumps import PeristalticPump

    pump = PeristalticPump(**CASE_II, peclet=100.0)
    pump.advance(2)
    state = pump.get_state()
    state["sim"].fluid = state["sim"].fluid.flow  # the deterministic part alone
    before = pump.sim.ns.u.copy()
    with pytest.raises(ValueError, match="must be a ThermalFlowState"):
        pump.set_state(state)
    assert np.array_equal(pump.sim.ns.u, before)  # nothing half-restored


@pytest.mark.parametrize("case", ["V", "II"])
@pytest.mark.backends("torch-float64", "torch-float32")
def test_thermal_noise_on_torch_is_the_same_draws(case, backend):
    """Peclet 30: case V (Brownian particles, the random finite-difference drift) and case II
    (the split deterministic + thermal flow) give the numpy rewards and positions to 1e-10
    (float32: the fixture's rtol; case II measured 6.0e-6 and 2.6e-7) from the same reset seed
    (the noise is drawn on the host from the same generators)."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    if backend["dtype"] == "float32" and case == "V":
        pytest.skip("case V in float32: the rewards differ from float64 by 5.0e-5 relative over "
                    "8 intervals (measured), too near the float32 rtol 1e-4 for a stable check")
    actions = np.random.default_rng(0).uniform(-1, 1, (8, 6)).astype(np.float32)
    runs = {}
    for bk, kw in (("numpy", {}), ("torch", backend["kwargs"])):
        env = gym.make("PeristalticPump-v1", case=case, peclet=30.0, **kw)
        env.reset(seed=3)
        runs[bk] = [env.step(a) for a in actions]
    tol = 1e-10 if backend["dtype"] == "float64" else backend["rtol"]
    rn = np.array([s[1] for s in runs["numpy"]])
    rt = np.array([s[1] for s in runs["torch"]])
    assert np.abs(rt - rn).max() <= tol * np.abs(rn).max()
    Yn, Yt = (np.asarray(runs[bk][-1][4]["positions"]) for bk in ("numpy", "torch"))
    assert np.abs(Yt - Yn).max() <= tol * np.abs(Yn).max()
