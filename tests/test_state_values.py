"""The state is a value at every level: ``BatchNavierStokes.step(state, load) -> (state,
failed)``, ``BatchThermalFlow.step`` and ``BatchFCMSimulation.step(state) -> (state, failed)``
leave the state they start from as it was, so that stepping twice from one state gives the
same numbers bit for bit, on every path of the step (one pass, sub-steps, masked rows, the
quasi-steady and coupled schemes, the thermal split, the stresslet iteration)."""

from __future__ import annotations

import numpy as np
import pytest

from solvers.backend import detached, to_numpy
from solvers.fcm import BatchFCMSimulation, Particles
from solvers.sem import BatchNavierStokes, box_mesh
from solvers.sem.thermal_flow import BatchThermalFlow

MESH = box_mesh((4.0, 2.0, 2.0), (2, 2, 2), 4)
B = 3


def _host(state) -> dict:
    """Host copies of every array of a state (and of its bookkeeping)."""
    out = {k: np.array(to_numpy(v)) for k, v in state.arrays().items()}
    for name in ("t", "nstep", "cfl", "substeps"):
        out[name] = np.array(getattr(state, name) if hasattr(state, name)
                             else getattr(state.fluid, name))
    return out


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _load(flows, seed: int = 0):
    load = np.random.default_rng(seed).standard_normal((B, *flows.shape_u)) * 0.2
    return flows.backend.asarray(load)


def _stepped(flows, steps: int = 3):
    state, load = flows.rest(), _load(flows)
    for _ in range(steps):
        state, failed = flows.step(state, load)
        assert not failed.any()
    return state, load


@pytest.mark.parametrize("path", ["one_pass", "cut", "masked"])
def test_fluid_step_leaves_its_state_and_repeats_bit_for_bit(path, backend):
    """From one state, two steps give the same state, and the state is unchanged: on the
    one-pass path, with every flow's step cut into sub-steps (a CFL limit below the flow's),
    and with some rows masked out (the others left as they were)."""
    flows = BatchNavierStokes(MESH, nu=1.0, dt=0.01, batch=B)
    flows.use_backend(backend["name"], dtype=backend["dtype"])
    state, load = _stepped(flows)
    before = _host(state)
    which = None
    if path == "cut":
        flows.cfl_max = 0.01
    elif path == "masked":
        which = np.array([True, False, True])
    one, _ = flows.step(state, load, which=which)
    two, _ = flows.step(state, load, which=which)
    assert _same(_host(state), before)
    assert _same(_host(one), _host(two))
    assert not _same(_host(one), before)
    if path == "cut":
        assert (one.substeps > 1).all()
    if path == "masked":  # the row left out is the state's
        assert np.array_equal(to_numpy(one.u[1]), before["u"][1])
        assert one.nstep[1] == state.nstep[1] and one.nstep[0] == state.nstep[0] + 1


def test_detached_state_steps_as_the_state(backend):
    """``map(detached)`` (the graph cut, the kept convective load computed again from the
    velocity) steps to the same numbers, bit for bit."""
    flows = BatchNavierStokes(MESH, nu=1.0, dt=0.01, batch=B)
    flows.use_backend(backend["name"], dtype=backend["dtype"])
    state, load = _stepped(flows)
    assert state.kept_convection() is not None
    cut = state.map(detached)
    assert cut.kept_convection() is None
    assert _same(_host(flows.step(state, load)[0]), _host(flows.step(cut, load)[0]))


@pytest.mark.parametrize("scheme", ["quasi_steady", "coupled", "thermal"])
def test_other_schemes_leave_their_state(scheme):
    """The quasi-steady and coupled schemes and the thermal split (two flows, its noise drawn
    from generators reseeded alike) step from a kept state to the same numbers."""
    if scheme == "thermal":
        flows = BatchThermalFlow(MESH, nu=1.0, dt=0.01, batch=B, kT=1e-3,
                                 rngs=[np.random.default_rng(k) for k in range(B)])
    else:
        flows = BatchNavierStokes(MESH, nu=1.0, dt=0.01, batch=B, scheme=scheme)
    state, load = _stepped(flows, 2)
    before = _host(state)
    results = []
    for _ in range(2):
        if scheme == "thermal":
            flows.rngs[:] = [np.random.default_rng(10 + k) for k in range(B)]
        results.append(_host(flows.step(state, load)[0]))
    assert _same(_host(state), before)
    assert _same(*results)


@pytest.mark.parametrize("dipole", ["torque", "stresslet"])
def test_fcm_step_leaves_its_state_and_repeats_bit_for_bit(dipole):
    """Two trapped, driven particles per simulation: the FCM step from one state (its fluid
    and particles) twice gives the same state, the state unchanged; with the stresslet
    iteration its masked re-steps start from the fluid before the step, the value itself."""
    template = Particles(Y=[[1.0, 0.0, 0.0], [3.0, 0.2, 0.0]], a=0.4,
                         stations=[[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]], trap_k=20.0,
                         trap_mask=[True, False, True])
    push = np.array([[0.0, 3.0, 0.0], [0.0, -2.0, 0.5]])
    sim = BatchFCMSimulation(BatchNavierStokes(MESH, nu=1.0, dt=0.02, batch=B), template,
                             dipole=dipole, drive=lambda t, Y, V: np.broadcast_to(push, Y.shape)
                             * np.cos(5 * t)[:, None, None])
    state, failed = sim.run(sim.rest(), 3)
    assert not failed.any()
    before = _host(state)
    one, two = sim.step(state)[0], sim.step(state)[0]
    assert _same(_host(state), before)
    assert _same(_host(one), _host(two))
    assert not np.array_equal(to_numpy(one.Y), before["Y"])
    if dipole == "stresslet":
        assert sim.timings.stresslet_iterations > 0
