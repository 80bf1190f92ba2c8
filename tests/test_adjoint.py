"""Gradients through the simulator on the torch backend (float64: the backend fixture's
torch-float64 entry, tests/conftest.py) against central finite differences of the numpy
backend: the pumped volume in the drive forces (case V, quasi-steady Stokes by the direct
solve; case II, the projection scheme; the gear), in the trap stiffness, the viscosity and the
drive frequency; the env's return in the actions. Checkpointing at control intervals
(micropump_env.adjoint): the gradient of the return from interval snapshots and re-runs equals
the one through the whole episode's graph, on the projection scheme (case II), with thermal
noise (the generators restored) and on the gear; the return is the same, and the env is left
where the episode ended."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import gymnasium as gym  # noqa: E402

import micropump_env  # noqa: E402, F401
from micropump_env.adjoint import episode_return_and_gradient  # noqa: E402
from micropump_env.pumps import PeristalticConfig  # noqa: E402
from micropump_env.pumps.gear import BatchGearPump  # noqa: E402
from micropump_env.pumps.peristaltic import BatchPeristalticPump  # noqa: E402
from solvers.backend import to_numpy  # noqa: E402

STEPS = 12  # fluid steps of the peristaltic volumes (1/16 of a period of case V and case II)
CASES = ("V", "II")
GEAR_STEPS = 4  # fluid steps of the gear's volume
GEAR_INTERVAL_STEPS = 4  # fluid steps per control interval of the gear env (T/128)
# every test of a gradient against finite differences runs on this entry of the backend
# fixture only: the differences of the float64 numpy backend are what it is checked against
FLOAT64 = pytest.mark.backends("torch-float64")


@pytest.mark.parametrize("env_id,kwargs,n", [
    ("PeristalticPump-v1", {"case": "II"}, 4),
    ("PeristalticPump-v1", {"case": "V", "peclet": 30.0}, 4),
    ("GearPump-v1", {}, 2)])
def test_checkpointed_gradient_equals_the_full_graph(env_id, kwargs, n):
    env = gym.make(env_id, backend="torch", **kwargs).unwrapped
    A = torch.tensor(np.random.default_rng(0).uniform(-0.8, 0.8,
                                                      (n, env.action_space.shape[0])))
    w = np.linspace(0.5, 1.5, n)
    res = {}
    for checkpoint in (False, True):
        env.reset(seed=2)
        J, g, rec = episode_return_and_gradient(env.control, lambda p, k: p[k][None], A, n,
                                                weights=w, checkpoint=checkpoint)
        assert rec["ok"]
        res[checkpoint] = (J, g, to_numpy(env.pump.sim.Y).copy())
    assert np.abs(res[True][1]).max() > 0
    assert res[True][0] == pytest.approx(res[False][0], rel=1e-12)
    assert np.abs(res[True][1] - res[False][1]).max() <= 1e-12 * np.abs(res[False][1]).max()
    assert np.array_equal(res[True][2], res[False][2])  # restored to the episode's end


def test_weights_are_checked():
    env = gym.make("PeristalticPump-v1", case="V", backend="torch").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="weights"):
        episode_return_and_gradient(env.control, lambda p, k: p[k][None],
                                    torch.zeros(2, 6), 2, weights=np.ones(3))


@pytest.mark.slow
def test_gradient_search_with_checkpoint_takes_the_same_steps(tmp_path):
    """`optimize gradient --checkpoint` evaluates the same values and gradients as without."""
    import json

    from micropump_env.cli import main

    logs = []
    for flag in ([], ["--checkpoint"]):
        out = tmp_path / ("ck" if flag else "plain")
        assert main(["optimize", "gradient", "--env-kwargs", '{"case": "V"}', "--K", "1",
                     "--budget", "2", "--out", str(out), "--json", *flag]) == 0
        logs.append(json.loads((out / "log.json").read_text()))
    for a, b in zip(*logs, strict=True):
        assert b["Q_over_a3omega"] == pytest.approx(a["Q_over_a3omega"], rel=1e-12)
        assert b["grad_norm"] == pytest.approx(a["grad_norm"], rel=1e-10)


# -- gradients against central finite differences of the numpy backend (float64) -------------
def _episode(backend_kwargs: dict, drive, case: str):
    """The flux of 2 pumps of ``case`` at each of STEPS fluid steps under the drive forces
    ``drive`` (2 x 6)."""
    pump = BatchPeristalticPump(2, PeristalticConfig(case=case), **backend_kwargs)
    pump.drive_override = drive
    Q = []
    for _ in range(STEPS):
        assert not pump.step().any()
        Q.append(pump.Q)
    return Q


@pytest.mark.parametrize("case", CASES)
@FLOAT64
def test_gradient_of_the_pumped_volume_matches_finite_differences(case, backend):
    """d(sum of Q over the steps)/d(drive forces) by reverse mode against central differences
    of the numpy backend in three random directions: relative error <= 1e-6."""
    rng = np.random.default_rng(1)
    P = BatchPeristalticPump(1, PeristalticConfig(case=case)).P
    D0 = rng.uniform(-1, 1, (2, 6)) * P
    Dt = torch.tensor(D0, requires_grad=True)
    sum(q.sum() for q in _episode(backend["kwargs"], Dt, case)).backward()
    g = Dt.grad.numpy()

    def volume(D):
        return sum(q.sum() for q in _episode({}, D, case))

    for _ in range(3):
        d = rng.standard_normal(D0.shape) * P
        h = 1e-4
        fd = (volume(D0 + h * d) - volume(D0 - h * d)) / (2 * h)
        print(f"case {case}: directional derivative {np.sum(g * d):.10g} (reverse mode), "
              f"{fd:.10g} (central difference), relative {abs(np.sum(g * d) / fd - 1):.1e}")
        assert np.sum(g * d) == pytest.approx(fd, rel=1e-6)


def _return_of(env, A):
    """The return of ``len(A)`` control intervals from reset seed 5 through ``control.step``."""
    env.reset(seed=5)
    return sum(env.control.step(A[k][None])["reward"][0] for k in range(len(A)))


@FLOAT64
def test_env_return_is_differentiable_in_the_actions(backend):
    """The return of 3 control intervals of case V through ``control.step`` is differentiable
    in the actions (3 x 6), checked against central differences of the numpy env in 2
    directions: relative error <= 1e-6."""
    rng = np.random.default_rng(4)
    acts = rng.uniform(-0.9, 0.9, (3, 6))
    env_t = gym.make("PeristalticPump-v1", case="V", **backend["kwargs"]).unwrapped
    env_n = gym.make("PeristalticPump-v1", case="V").unwrapped
    At = torch.tensor(acts, requires_grad=True)
    _return_of(env_t, At).backward()
    for _ in range(2):
        d = rng.standard_normal(acts.shape)
        h = 1e-5
        fd = (_return_of(env_n, acts + h * d) - _return_of(env_n, acts - h * d)) / (2 * h)
        assert np.sum(At.grad.numpy() * d) == pytest.approx(fd, rel=1e-6)


@FLOAT64
def test_gradient_in_the_trap_stiffness_matches_finite_differences(backend):
    """A physical parameter: d(sum of Q over 12 steps)/d(trap stiffness), the stiffness a
    tensor in the torch state, against a central difference of the numpy backend."""

    def volume(k, backend_kwargs):
        pump = BatchPeristalticPump(1, PeristalticConfig(case="V"), **backend_kwargs)
        trap_k = k.reshape(1, 1).expand(1, pump.sim.n) if backend_kwargs else np.full(
            (1, pump.sim.n), k)
        pump.state = pump.state.replace(trap_k=trap_k)
        return sum(pump.step() is not None and pump.Q.sum() for _ in range(STEPS))

    k0 = float(BatchPeristalticPump(1, PeristalticConfig(case="V")).state.trap_k[0, 0])
    kt = torch.tensor(k0, requires_grad=True)
    volume(kt, backend["kwargs"]).backward()
    h = 1e-4 * k0
    fd = (volume(k0 + h, {}) - volume(k0 - h, {})) / (2 * h)
    assert kt.grad.item() == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize("case,name", [("II", "nu"), ("II", "omega"), ("V", "nu"),
                                       ("V", "omega")])
@FLOAT64
def test_gradient_in_viscosity_and_frequency_matches_finite_differences(case, name, backend):
    """d(sum of Q over 12 steps)/d(nu) and /d(omega) (at a fixed number of steps per period,
    drive force, trap stiffness and contact force) by reverse mode, against central
    differences of numpy pumps built at nu +- h or omega +- h: relative error <= 1e-6."""
    base = PeristalticConfig(case=case).resolved()
    fixed = {"P": BatchPeristalticPump(1, PeristalticConfig(case=case)).P,
             "trap_k": base.trap_k, "contact_force": base.contact_force,
             "steps_per_period": base.steps_per_period, "scheme": base.scheme}
    x0 = float(getattr(base, name))

    def volume(x, backend_kwargs):
        cfg = PeristalticConfig(case=case, **fixed, **{name: float(to_numpy(x))})
        pump = BatchPeristalticPump(1, cfg, **backend_kwargs)
        if backend_kwargs:
            pump.differentiate_in(**{name: x})
        total = 0.0
        for _ in range(STEPS):
            assert not pump.step().any()
            total = total + pump.Q.sum()
        return total

    xt = torch.tensor(x0, dtype=torch.float64, requires_grad=True)
    volume(xt, backend["kwargs"]).backward()
    h = 1e-4 * x0  # the differences: truncation O(h^2) ~ 1e-8, round-off ~ 1e-13 / h
    fd = (volume(x0 + h, {}) - volume(x0 - h, {})) / (2 * h)
    print(f"d volume / d {name} (case {case}): {xt.grad.item():.10g} (reverse mode), "
          f"{fd:.10g} (central difference), volume {volume(x0, {}):.6g}")
    assert abs(fd) * x0 > 1e-3 * abs(volume(x0, {}))  # a gradient that matters
    assert xt.grad.item() == pytest.approx(fd, rel=1e-6)


def test_differentiate_in_refuses_what_it_cannot_do():
    pump = BatchPeristalticPump(1, PeristalticConfig(case="V"))
    with pytest.raises(ValueError, match="needs the torch backend"):
        pump.differentiate_in(nu=torch.tensor(pump.cfg.nu, dtype=torch.float64))
    pump = BatchPeristalticPump(1, PeristalticConfig(case="V"), backend="torch")
    with pytest.raises(ValueError, match="must hold the flows' nu"):
        pump.differentiate_in(nu=torch.tensor(2 * pump.cfg.nu, dtype=torch.float64))
    with pytest.raises(ValueError, match="must hold the pumps' omega"):
        pump.differentiate_in(omega=torch.tensor(3 * pump.omega, dtype=torch.float64))


# -- the gear ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def gear():
    return BatchGearPump(1)


@FLOAT64
def test_gear_env_return_is_differentiable_in_the_actions(gear, gear_projection_on_torch, backend):
    """The return of 3 control intervals (4 fluid steps each) of gym.make("GearPump-v1",
    backend="torch") through ``control.step`` is differentiable in the actions (the spin
    rates), against a central difference of the numpy env: relative error <= 1e-6."""
    interval = GEAR_INTERVAL_STEPS * gear.dt
    env_t = gym.make("GearPump-v1", control_interval=interval, **backend["kwargs"]).unwrapped
    env_n = gym.make("GearPump-v1", control_interval=interval).unwrapped
    rng = np.random.default_rng(6)
    acts = rng.uniform(-0.9, 0.9, (3, 2))
    At = torch.tensor(acts, requires_grad=True)
    _return_of(env_t, At).backward()
    d = rng.standard_normal(acts.shape)
    h = 1e-5
    fd = (_return_of(env_n, acts + h * d) - _return_of(env_n, acts - h * d)) / (2 * h)
    assert np.sum(At.grad.numpy() * d) == pytest.approx(fd, rel=1e-6)


def _gear_volume(backend_kwargs: dict, offset):
    """The pumped volume (sum of Q) over GEAR_STEPS fluid steps of a gear pump whose drive
    forces have ``offset`` (1, 4, 3) added."""
    pump = BatchGearPump(1, **backend_kwargs)
    law = pump.drive_law
    pump.drive_law = lambda drive, t, Y, V: law(drive, t, Y, V) + offset
    total = 0.0
    for _ in range(GEAR_STEPS):
        assert not pump.step().any()
        total = total + pump.Q.sum()
    return total


@FLOAT64
def test_gradient_of_the_gear_volume_in_the_drive_forces(gear, gear_projection_on_torch, backend):
    """d(pumped volume)/d(drive forces) by reverse mode against central differences of the
    numpy backend in three random directions: relative error <= 1e-6."""
    rng = np.random.default_rng(7)
    scale = gear.force_scale
    D0 = rng.uniform(-0.2, 0.2, (1, 4, 3)) * scale
    Dt = torch.tensor(D0, requires_grad=True)
    _gear_volume(backend["kwargs"], Dt).backward()
    g = Dt.grad.numpy()
    assert np.isfinite(g).all() and np.abs(g).max() > 0
    for _ in range(3):
        d = rng.standard_normal(D0.shape) * scale
        h = 1e-4
        fd = (_gear_volume({}, D0 + h * d) - _gear_volume({}, D0 - h * d)) / (2 * h)
        assert np.sum(g * d) == pytest.approx(fd, rel=1e-6)
