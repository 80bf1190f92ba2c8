import numpy as np
import pytest

from solvers.exact import taylor_green
from solvers.sem.mesh import box_mesh
from solvers.sem.navier_stokes import CFLError, NavierStokes, SimulationBlowUpError
from solvers.sem.operators import Operators


@pytest.fixture(scope="module")
def tg_ops():
    return Operators(box_mesh((2 * np.pi, 2 * np.pi, 1.0), (4, 4, 1), 12,
                              periodic=(True, True, True)))


def _tg_error(ops, n, T=0.25, nu=0.1, scheme="projection"):
    P = ops.pressure_points()
    _, p0 = taylor_green(*P, 0.0, nu)
    u0, _ = taylor_green(*ops.free_coordinates(), 0.0, nu)
    ns = NavierStokes(ops, nu, T / n, scheme=scheme)
    ns.set_initial_condition(u0, p0 - np.sum(ops.mass_p * p0) / ops.mass_p.sum())
    ns.run(n)
    ue, _ = taylor_green(*ops.free_coordinates(), T, nu)
    return float(np.abs(ns.u - ue).max())


def test_bdf2_second_order_in_dt(tg_ops):
    n = np.array([16, 32, 64])
    e = np.array([_tg_error(tg_ops, k) for k in n])
    rate = -np.polyfit(np.log(1.0 / n), np.log(e), 1)[0] * -1
    assert abs(rate - 2) < 0.2, (e, rate)


def test_coupled_scheme_matches_projection(tg_ops):
    assert abs(_tg_error(tg_ops, 16, scheme="coupled") - _tg_error(tg_ops, 16)) < 1e-7


def _tg_run(ops, dt, n, nu=0.1, cfl_max=0.5):
    P = ops.pressure_points()
    _, p0 = taylor_green(*P, 0.0, nu)
    u0, _ = taylor_green(*ops.free_coordinates(), 0.0, nu)
    ns = NavierStokes(ops, nu, dt, cfl_max=cfl_max)
    ns.set_initial_condition(u0, p0 - np.sum(ops.mass_p * p0) / ops.mass_p.sum())
    subs = []
    for _ in range(n):
        ns.step()
        subs.append(ns.substeps)
    ue, _ = taylor_green(*ops.free_coordinates(), dt * n, nu)
    return ns, float(np.abs(ns.u - ue).max()), subs


def test_a_step_past_the_cfl_limit_is_sub_stepped(tg_ops):
    # dt = 0.5 has CFL 12 on this flow: 32 sub-steps of 1/64, the same arithmetic as 64
    # uniform steps of 1/64 (up to the last bits), and the time levels kept exactly
    ns, err, subs = _tg_run(tg_ops, 0.5, 2)
    fine, err_fine, subs_fine = _tg_run(tg_ops, 1 / 64, 64)
    assert subs == [32, 32] and set(subs_fine) == {1}
    assert ns.t == 1.0 and ns.nstep == 2 and ns.cfl <= ns.cfl_max
    assert np.abs(ns.u - fine.u).max() < 1e-12 and err == pytest.approx(err_fine, rel=1e-6)


def test_sub_steps_shrink_and_grow_with_second_order(tg_ops):
    # a decaying flow: fewer sub-steps as it slows (variable-step BDF2/EXT2 at every change)
    _, e1, subs = _tg_run(tg_ops, 0.5, 4, nu=0.5, cfl_max=0.5)
    _, e2, subs2 = _tg_run(tg_ops, 0.5, 4, nu=0.5, cfl_max=0.25)
    assert subs[0] > subs[-1] > 1 and subs2[0] == 2 * subs[0]
    assert 3.0 < e1 / e2 < 4.5  # halving every sub-step: second order
    _, e_uniform, _ = _tg_run(tg_ops, 2.0 / 32, 32, nu=0.5, cfl_max=2.0)
    assert e1 < 2.5 * e_uniform  # within ~2x of a uniform run as long as its longest step


def test_cfl_beyond_the_finest_sub_step_fails(tg_ops):
    u0, _ = taylor_green(*tg_ops.free_coordinates(), 0.0, 0.1)
    ns = NavierStokes(tg_ops, 0.1, 1000.0)
    ns.set_initial_condition(u0)
    with pytest.raises(CFLError, match="dt=1000 exceeds the convective stability limit .* "
                                       "and 64 sub-steps would not"):
        ns.step()


def test_blow_up_is_reported():
    ops = Operators(box_mesh((2.0, 2.0, 2.0), (1, 1, 1), 3))
    ns = NavierStokes(ops, 1.0, 0.01, convection=False)
    u = ops.zeros_u()
    u[0, 0, 0] = np.inf
    ns.set_initial_condition(u)
    with pytest.raises(SimulationBlowUpError, match="step 1"):
        ns.step()


@pytest.mark.parametrize("kw, match", [({"dt": 0.0}, "dt=0.0"), ({"dt": -1.0}, "dt=-1.0"),
                                       ({"nu": 0.0}, "nu=0.0"), ({"scheme": "x"}, "scheme")])
def test_bad_parameters(kw, match):
    ops = Operators(box_mesh((2.0, 2.0, 2.0), (1, 1, 1), 3))
    args = {"nu": 1.0, "dt": 0.1, **kw}
    with pytest.raises(ValueError, match=match):
        NavierStokes(ops, **args)


def test_quasi_steady_mode_is_steady_stokes():
    ops = Operators(box_mesh((2.0, 6.0, 4.0), (1, 3, 2), 6))
    ns = NavierStokes(ops, 1000.0, 0.01, scheme="quasi_steady", forcing=(1.0, 0, 0))
    u1 = ns.step().copy()
    u2 = ns.step()
    assert np.abs(u2 - u1).max() < 1e-12 * np.abs(u1).max()
    assert ns.flux() > 0


def test_snapshot_restore_continues_identically():
    ops = Operators(box_mesh((4.0, 2.0, 2.0), (2, 1, 1), 4))
    ns = NavierStokes(ops, 1.0, 0.01, forcing=(1.0, 0.0, 0.0))
    ns.run(3)
    snap = ns.get_state()
    a = ns.run(4).copy()
    ns.set_state(snap)
    np.testing.assert_array_equal(ns.run(4), a)


def test_a_cut_in_a_later_sub_step_names_the_step_by_its_start(tg_ops):
    """A flow that passes its first sub-step and then speeds up past 64 sub-steps (a huge
    body force) fails naming its step by the step's start time, and says how far into the
    step it got, not a mid-step time as the step's."""
    u0, _ = taylor_green(*tg_ops.free_coordinates(), 0.0, 0.1)
    dr_min = NavierStokes(tg_ops, 0.1, 1.0).flows.dr_min
    dt = 1.5 * 0.5 * dr_min  # the whole step's CFL number 0.75: two sub-steps at the start
    ns = NavierStokes(tg_ops, 0.1, dt, cfl_max=0.5)
    ns.set_initial_condition(u0)
    force = np.zeros((3, *tg_ops.mass_local.shape))
    force[0] = 1e3  # um/s^2: the first sub-step leaves the flow ~20x faster
    with pytest.raises(CFLError, match=r"at step 1 \(t=0\): .* 64 sub-steps would not "
                                       r"\(after \d+/64 of the step, at t=0\.0\d+\)"):
        ns.step(body_force=force)
