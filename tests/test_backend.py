"""The torch backend of the batched core: agreement with numpy in float64 and exact gradients
against central finite differences of the numpy backend, on case V (quasi-steady Stokes, direct
solve) and case II (the projection scheme: convection, Helmholtz and pressure solves by fast
diagonalisation). Skipped without torch; the numpy core never imports it."""

import subprocess
import sys

import numpy as np
import pytest

from micropump_env.pumps import PeristalticConfig
from micropump_env.pumps.peristaltic import BatchPeristalticPump
from solvers.backend import get_backend, on_backend, to_numpy
from solvers.fcm.envelopes import torque_dipole
from solvers.sem import StokesSolver

torch = pytest.importorskip("torch")

STEPS = 12  # fluid steps of the episode checked (1/16 of a period of case V and case II)
CASES = ("V", "II")


def test_core_imports_without_torch():
    code = ("import sys; import solvers.backend, solvers.sem, solvers.fcm, micropump_env; "
            "sys.exit(int('torch' in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_backend_arguments_are_checked():
    with pytest.raises(ValueError, match="backend='jax'"):
        get_backend("jax")
    with pytest.raises(ValueError, match="dtype='float16'"):
        get_backend("torch", dtype="float16")
    with pytest.raises(ValueError, match="device='cuda'.*numpy backend"):
        get_backend("numpy", device="cuda")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            get_backend("torch", device="cuda")


@pytest.fixture(scope="module")
def pump_V():
    return BatchPeristalticPump(2, PeristalticConfig(case="V"))


def test_direct_stokes_solve_agrees_and_is_differentiable(pump_V):
    ops = pump_V.ops
    solver = StokesSolver(ops, 1000.0, 0.0, method="direct")
    rng = np.random.default_rng(0)
    F = rng.standard_normal((3, 3, *ops.shape_u)) * ops.B
    u, p = solver.solve(F)
    bk = get_backend("torch")
    Ft = bk.asarray(F).requires_grad_(True)
    ut, pt = on_backend(solver, bk).solve(Ft)
    assert np.abs(to_numpy(ut) - u).max() <= 1e-12 * np.abs(u).max()
    assert np.abs(to_numpy(pt) - p).max() <= 1e-12 * np.abs(p).max()
    c = rng.standard_normal(u.shape)
    (bk.asarray(c) * ut).sum().backward()
    d = rng.standard_normal(F.shape)
    eps = 1e-3  # J is linear in F: the central difference is exact up to round-off
    fd = (np.sum(c * solver.solve(F + eps * d)[0]) - np.sum(c * solver.solve(F - eps * d)[0])
          ) / (2 * eps)
    assert np.sum(to_numpy(Ft.grad) * d) == pytest.approx(fd, rel=1e-9)


def test_envelopes_and_dipoles_agree(pump_V):
    sim = pump_V.sim
    bk = get_backend("torch")
    Y = sim.Y.reshape(-1, 3) + np.random.default_rng(2).normal(0, 0.3, (2 * sim.n, 3))
    a = np.tile(sim.a, 2)
    A, Bc = sim.fcm.envelope_factors(Y, a)
    At, Bt = on_backend(sim.fcm, bk).envelope_factors(bk.asarray(Y), bk.asarray(a))
    assert np.abs(to_numpy(At) - A).max() <= 1e-12 * np.abs(A).max()
    assert np.abs(to_numpy(Bt) - Bc).max() <= 1e-12 * np.abs(Bc).max()
    T = np.random.default_rng(3).standard_normal((5, 3))
    eps = np.zeros((3, 3, 3))
    eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
    eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
    assert np.allclose(torque_dipole(T), 0.5 * np.einsum("ijk,nk->nij", eps, T), atol=1e-15)


def _episode(backend: str, drive=None, case: str = "V"):
    pump = BatchPeristalticPump(2, PeristalticConfig(case=case))
    if backend == "torch":
        pump.sim.use_backend("torch")
    if drive is not None:
        pump.drive_override = drive
    Q, Y = [], []
    for _ in range(STEPS):
        assert not pump.sim.step().any()
        Q.append(pump.sim.ns.flux())
        Y.append(np.array(to_numpy(pump.sim.Y)))  # a copy: numpy moves Y in place
    return Q, Y


@pytest.mark.parametrize("case", CASES)
def test_torch_episode_agrees_with_numpy_in_float64(case):
    Qn, Yn = _episode("numpy", case=case)
    Qt, Yt = _episode("torch", case=case)
    q_scale = np.abs(Qn).max()  # relative to the episode's flux (the first steps' is ~0)
    for qn, qt, yn, yt in zip(Qn, Qt, Yn, Yt, strict=True):
        assert np.abs(to_numpy(qt) - qn).max() <= 1e-10 * q_scale
        assert np.abs(to_numpy(yt) - yn).max() <= 1e-10 * np.abs(yn).max()


@pytest.mark.parametrize("case", CASES)
def test_gradient_of_the_pumped_volume_matches_finite_differences(case):
    """d(sum of Q over the steps)/d(drive forces) by reverse mode against central differences
    of the numpy backend in three random directions: relative error <= 1e-6."""
    rng = np.random.default_rng(1)
    P = BatchPeristalticPump(1, PeristalticConfig(case=case)).P
    D0 = rng.uniform(-1, 1, (2, 6)) * P
    Dt = torch.tensor(D0, requires_grad=True)
    Qt, _ = _episode("torch", Dt, case)
    sum(q.sum() for q in Qt).backward()
    g = Dt.grad.numpy()

    def volume(D):
        return sum(q.sum() for q in _episode("numpy", D, case)[0])

    for _ in range(3):
        d = rng.standard_normal(D0.shape) * P
        h = 1e-4
        fd = (volume(D0 + h * d) - volume(D0 - h * d)) / (2 * h)
        print(f"case {case}: directional derivative {np.sum(g * d):.10g} (reverse mode), "
              f"{fd:.10g} (central difference), relative {abs(np.sum(g * d) / fd - 1):.1e}")
        assert np.sum(g * d) == pytest.approx(fd, rel=1e-6)


def test_env_on_torch_agrees_and_its_return_is_differentiable_in_the_actions():
    """gym.make(..., backend="torch") gives the numpy env's observations and rewards; the
    return of 3 control intervals through ``control.step`` is differentiable in the actions
    (3 x 6), checked against central differences of the numpy env."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    rng = np.random.default_rng(4)
    acts = rng.uniform(-0.9, 0.9, (3, 6))
    envs = {bk: gym.make("PeristalticPump-v1", case="V", backend=bk).unwrapped
            for bk in ("numpy", "torch")}
    obs = {bk: env.reset(seed=5)[0] for bk, env in envs.items()}
    assert np.array_equal(obs["numpy"], obs["torch"])
    for a in acts:
        (on, rn, *_), (ot, rt, *_) = (envs[bk].step(a.astype(np.float32))
                                      for bk in ("numpy", "torch"))
        assert abs(rt - rn) <= 1e-10 * abs(rn)
        assert np.abs(ot - on).max() <= 1e-6  # float32 observations

    def ret(env, A):
        env.reset(seed=5)
        return sum(env.control.step(A[k][None])["reward"][0] for k in range(len(A)))

    At = torch.tensor(acts, requires_grad=True)
    ret(envs["torch"], At).backward()
    for _ in range(2):
        d = rng.standard_normal(acts.shape)
        h = 1e-5
        fd = (ret(envs["numpy"], acts + h * d) - ret(envs["numpy"], acts - h * d)) / (2 * h)
        assert np.sum(At.grad.numpy() * d) == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize("case", CASES)
def test_a_full_env_episode_on_torch_agrees_with_numpy(case):
    """A whole episode (64 control intervals, random actions) of gym.make(..., case) on both
    backends, float64: rewards, fluxes and positions to 1e-10 relative, the observations to
    their float32 rounding."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    envs = {bk: gym.make("PeristalticPump-v1", case=case, backend=bk) for bk in ("numpy", "torch")}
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


@pytest.mark.parametrize("case", CASES)
def test_thermal_noise_on_torch_is_the_same_draws(case):
    """Peclet 30: case V (Brownian particles, the random finite-difference drift) and case II
    (the split deterministic + thermal flow) give the numpy rewards and positions to 1e-10
    from the same reset seed (the noise is drawn on the host from the same generators)."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    actions = np.random.default_rng(0).uniform(-1, 1, (8, 6)).astype(np.float32)
    runs = {}
    for bk in ("numpy", "torch"):
        env = gym.make("PeristalticPump-v1", case=case, peclet=30.0, backend=bk)
        env.reset(seed=3)
        runs[bk] = [env.step(a) for a in actions]
    rn = np.array([s[1] for s in runs["numpy"]])
    rt = np.array([s[1] for s in runs["torch"]])
    assert np.abs(rt - rn).max() <= 1e-10 * np.abs(rn).max()
    Yn, Yt = (np.asarray(runs[bk][-1][4]["positions"]) for bk in ("numpy", "torch"))
    assert np.abs(Yt - Yn).max() <= 1e-10 * np.abs(Yn).max()


def test_wave_drive_on_torch_is_the_same_drive():
    from agents.waveforms import WaveDrive

    drive = WaveDrive(6, 3)
    x = drive.baseline() + np.random.default_rng(6).normal(0, 0.1, drive.dim)
    tau = np.linspace(0.0, 7.0, 13)
    got = drive.actions(torch.tensor(x), tau).numpy()
    assert np.abs(got - drive.actions(x, tau)).max() <= 1e-14


def test_optimize_gradient_cli_writes_a_best_json_that_evaluate_reads(tmp_path):
    import json

    from micropump_env.cli import main

    out = tmp_path / "grad"
    rc = main(["optimize", "gradient", "--env-kwargs", '{"case": "V"}', "--K", "1",
               "--budget", "2", "--out", str(out), "--json"])
    assert rc == 0
    best = json.loads((out / "best.json").read_text())
    assert best["evaluations"] == 2 and best["search"]["space"] == "wave"
    log = json.loads((out / "log.json").read_text())
    assert [r["periods_forward"] for r in log] == [2, 4]
    from agents.cmaes import load_drive

    drive, x = load_drive(str(out / "best.json"), "PeristalticPump-v1")
    assert len(x) == drive.dim


def test_gradient_in_the_trap_stiffness_matches_finite_differences():
    """A physical parameter: d(sum of Q over 12 steps)/d(trap stiffness), the stiffness a
    tensor in the torch state, against a central difference of the numpy backend."""

    def volume(k, backend):
        pump = BatchPeristalticPump(1, PeristalticConfig(case="V"), backend=backend)
        if backend == "torch":
            pump.sim.trap_k = k.reshape(1, 1).expand(1, pump.sim.n)
        else:
            pump.sim.trap_k[:] = k
        return sum(pump.sim.step() is not None and pump.sim.ns.flux().sum()
                   for _ in range(STEPS))

    k0 = float(BatchPeristalticPump(1, PeristalticConfig(case="V")).sim.trap_k[0, 0])
    kt = torch.tensor(k0, requires_grad=True)
    volume(kt, "torch").backward()
    h = 1e-4 * k0
    fd = (volume(k0 + h, "numpy") - volume(k0 - h, "numpy")) / (2 * h)
    assert kt.grad.item() == pytest.approx(fd, rel=1e-6)


def test_open_loop_cli_optimizes_free_actions(tmp_path):
    import json

    from micropump_env.cli import main

    out = tmp_path / "ol"
    assert main(["optimize", "open-loop", "--env-kwargs", '{"case": "V"}', "--intervals", "3",
                 "--budget", "2", "--out", str(out), "--json"]) == 0
    res = json.loads((out / "actions.json").read_text())
    assert np.asarray(res["actions"]).shape == (3, 6)
    assert np.all(np.abs(res["actions"]) <= 1.0)
    # the best evaluation is at least the first (float32 actions on the numpy env: 1e-6)
    assert res["return"] >= res["initial_return"] - 1e-6 * abs(res["initial_return"])
    assert (out / "actions.png").stat().st_size > 10_000
    assert main(["optimize", "open-loop", "--initial", "sideways", "--out",
                 str(tmp_path / "bad")]) == 2


@pytest.mark.parametrize("case,name", [("II", "nu"), ("II", "omega"), ("V", "nu"),
                                       ("V", "omega")])
def test_gradient_in_viscosity_and_frequency_matches_finite_differences(case, name):
    """d(sum of Q over 12 steps)/d(nu) and /d(omega) (at a fixed number of steps per period,
    drive force, trap stiffness and contact force) by reverse mode, against central
    differences of numpy pumps built at nu +- h or omega +- h: relative error <= 1e-6."""
    base = PeristalticConfig(case=case).resolved()
    fixed = {"P": BatchPeristalticPump(1, PeristalticConfig(case=case)).P,
             "trap_k": base.trap_k, "contact_force": base.contact_force,
             "steps_per_period": base.steps_per_period, "scheme": base.scheme}
    x0 = float(getattr(base, name))

    def volume(x, backend):
        cfg = PeristalticConfig(case=case, **fixed, **{name: float(to_numpy(x))})
        pump = BatchPeristalticPump(1, cfg, backend=backend)
        if backend == "torch":
            pump.differentiate_in(**{name: x})
        total = 0.0
        for _ in range(STEPS):
            assert not pump.sim.step().any()
            total = total + pump.sim.ns.flux().sum()
        return total

    xt = torch.tensor(x0, dtype=torch.float64, requires_grad=True)
    volume(xt, "torch").backward()
    h = 1e-4 * x0  # the differences: truncation O(h^2) ~ 1e-8, round-off ~ 1e-13 / h
    fd = (volume(x0 + h, "numpy") - volume(x0 - h, "numpy")) / (2 * h)
    print(f"d volume / d {name} (case {case}): {xt.grad.item():.10g} (reverse mode), "
          f"{fd:.10g} (central difference), volume {volume(x0, 'numpy'):.6g}")
    assert abs(fd) * x0 > 1e-3 * abs(volume(x0, "numpy"))  # a gradient that matters
    assert xt.grad.item() == pytest.approx(fd, rel=1e-6)


def test_snapshots_and_warm_starts_on_torch():
    """get_state / set_state of a torch pump (host copies, set out of place) continue
    identically, and a warm-started env (which restores a settled snapshot) agrees with
    numpy."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    pump = BatchPeristalticPump(1, PeristalticConfig(case="V"), backend="torch")
    for _ in range(3):
        pump.sim.step()
    snap = pump.get_state(0)
    Y = []
    for _ in range(2):
        pump.set_state(0, snap)
        for _ in range(3):
            pump.sim.step()
        Y.append(to_numpy(pump.sim.Y).copy())
    assert np.array_equal(Y[0], Y[1])
    envs = {bk: gym.make("PeristalticPump-v1", case="V", backend=bk, warm_start=True)
            for bk in ("numpy", "torch")}
    obs = {bk: env.reset(seed=3)[0] for bk, env in envs.items()}
    assert np.array_equal(obs["numpy"], obs["torch"])
    a = np.full(6, 0.5, dtype=np.float32)
    rn, rt = (envs[bk].step(a)[1] for bk in ("numpy", "torch"))
    assert abs(rt - rn) <= 1e-10 * abs(rn)


def test_differentiate_in_refuses_what_it_cannot_do():
    pump = BatchPeristalticPump(1, PeristalticConfig(case="V"))
    with pytest.raises(ValueError, match="needs the torch backend"):
        pump.differentiate_in(nu=torch.tensor(pump.cfg.nu, dtype=torch.float64))
    pump = BatchPeristalticPump(1, PeristalticConfig(case="V"), backend="torch")
    with pytest.raises(ValueError, match="must hold the flows' nu"):
        pump.differentiate_in(nu=torch.tensor(2 * pump.cfg.nu, dtype=torch.float64))
    with pytest.raises(ValueError, match="must hold the pumps' omega"):
        pump.differentiate_in(omega=torch.tensor(3 * pump.omega, dtype=torch.float64))
