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
    fluid = getattr(state, "fluid", state)
    fluid = getattr(fluid, "flow", fluid)  # the thermal split: its advecting part
    for name in ("t", "nstep", "cfl", "substeps", "n_hist", "h_prev"):
        out[name] = np.array(getattr(fluid, name))
    if hasattr(state, "first"):
        out["first"] = np.array(state.first)
    out["failures"] = np.array([repr(e) for e in state.failures])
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


@pytest.mark.parametrize("kind", ["peristaltic", "gear"])
def test_pump_step_is_a_function_of_the_pump_state(kind):
    """``BatchPump.step_state(value) -> (value, failed)``: the drive's own arrays (an action
    drive, a gear's angles) are part of the value; stepping twice from one value gives the
    same value, the value unchanged, and the held pumps step to the same numbers."""
    from micropump_env.pumps import PeristalticConfig
    from micropump_env.pumps.gear import BatchGearPump
    from micropump_env.pumps.peristaltic import BatchPeristalticPump

    if kind == "gear":
        pump = BatchGearPump(2)
    else:
        pump = BatchPeristalticPump(2, PeristalticConfig(case="V"))
        pump.drive_override = np.random.default_rng(0).uniform(-1, 1, (2, 6)) * pump.P
    for _ in range(2):
        assert not pump.step().any()
    value = pump.value
    before = {k: np.array(to_numpy(v)) for k, v in value.arrays().items()}
    one, two = pump.step_state(value)[0], pump.step_state(value)[0]
    assert {k: np.array(to_numpy(v)) for k, v in value.arrays().items()}.keys() == before.keys()
    assert all(np.array_equal(to_numpy(v), before[k]) for k, v in value.arrays().items())
    for k, v in one.arrays().items():
        assert np.array_equal(to_numpy(v), to_numpy(two.arrays()[k])), k
    assert not pump.step().any()
    assert all(np.array_equal(to_numpy(v), to_numpy(one.arrays()[k]))
               for k, v in pump.value.arrays().items())
    if kind == "gear":  # the angles advanced by the step, in the value
        assert np.allclose(to_numpy(one.drive["theta"]),
                           before["theta"] + before["spin"] * pump.dt, rtol=0, atol=1e-15)


def test_rest_fields_are_their_own_arrays_and_a_step_settles_once():
    """The fields of a state at rest are separate arrays (writing one leaves the others), and
    a begun step is settled once: a second ``settle`` is refused instead of changing the
    state the first returned."""
    flows = BatchNavierStokes(MESH, nu=1.0, dt=0.01, batch=B)
    rest = flows.rest()
    fields = list(rest.arrays().values())
    assert len({id(x) for x in fields}) == len(fields)
    assert not any(np.shares_memory(a, b) for i, a in enumerate(fields) for b in fields[i + 1:])
    pending = flows.begin(rest, _load(flows))
    state, _ = flows.settle(pending, pending.checks)
    assert (state.nstep == 1).all()
    with pytest.raises(ValueError, match="settled already"):
        flows.settle(pending, pending.checks)
    assert (state.nstep == 1).all()


def test_stresslet_step_keeps_the_fluid_failure_in_the_fluid_state():
    """A flow that fails in the stresslet iteration's first fluid step (a non-finite drive
    force) is named in the fluid's own state too, not only in the simulation's."""
    template = Particles(Y=[[1.0, 0.0, 0.0]], a=0.4)
    bad = np.zeros((B, 1, 3))
    bad[1, 0, 1] = np.nan
    sim = BatchFCMSimulation(BatchNavierStokes(MESH, nu=1.0, dt=0.02, batch=B), template,
                             dipole="stresslet", drive=lambda t, Y, V: bad)
    state, failed = sim.step(sim.rest())
    assert failed.tolist() == [False, True, False]
    assert isinstance(state.failures[1], ValueError)
    assert state.fluid.failures[1] is state.failures[1]
    assert state.fluid.failures[0] is None and state.fluid.failures[2] is None


def test_control_interval_is_a_function_of_the_pump_state_and_the_actions():
    """``PumpControl.advance(value, actions) -> (value, out)``: one control interval of the
    vector env's pumps from a kept state, twice, gives the same rewards and state, the state
    unchanged; the held env's ``step`` with the same actions gives the same numbers."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    venv = gym.make_vec("PeristalticPump-v1", num_envs=2, vectorization_mode="vector_entry_point",
                        case="V")
    venv.reset(seed=0)
    control = venv.unwrapped.control
    act = np.random.default_rng(1).uniform(-1, 1, (2, control.action_space.shape[0]))
    venv.step(act)
    value = control.pump.value
    before = {k: np.array(to_numpy(v)) for k, v in value.arrays().items()}
    (one, a), (two, b) = control.advance(value, act), control.advance(value, act)
    assert all(np.array_equal(to_numpy(v), before[k]) for k, v in value.arrays().items())
    assert np.array_equal(to_numpy(a["reward"]), to_numpy(b["reward"]))
    assert all(np.array_equal(to_numpy(v), to_numpy(two.arrays()[k]))
               for k, v in one.arrays().items())
    _, reward, *_ = venv.step(act)
    assert np.array_equal(reward, to_numpy(a["reward"]))
    venv.close()


@pytest.mark.parametrize("field,bad_value", [("u", np.nan), ("p", np.nan), ("u_prev", np.inf),
                                             ("n_prev", -np.inf)])
def test_a_snapshot_with_a_non_finite_field_is_refused_by_name(field, bad_value):
    """A fluid snapshot that holds NaN (a blown-up state saved, or an edited file) is refused
    when set, naming the field, as a particle snapshot is, instead of stepping on as NaN; the
    state it would replace is left as it was."""
    flows = BatchNavierStokes(MESH, nu=1.0, dt=0.01, batch=B)
    state, _ = _stepped(flows, steps=2)
    snap = state.row(1)
    assert flows.set_state(state, 0, snap) is not None  # the snapshot as taken is accepted
    bad = np.array(getattr(snap, field), dtype=float)
    bad.flat[bad.size // 2] = bad_value
    setattr(snap, field, bad)
    before = _host(state)
    with pytest.raises(ValueError, match=f"fluid {field} holds NaN or infinite values"):
        flows.set_state(state, 0, snap)
    assert _same(_host(state), before)


def test_a_stepper_that_used_its_thread_pool_pickles_and_steps_alike():
    """A batch stepper with threads > 1 that has stepped (so holds a thread pool) pickles; the
    copy makes its own pool and steps to the same numbers bit for bit."""
    import pickle

    flows = BatchNavierStokes(MESH, nu=1.0, dt=0.01, batch=B, threads=2)
    state, load = _stepped(flows)
    flows.cfl_max = 0.01  # the sub-stepping march: its parts run in the pool
    state, _ = flows.step(state, load)
    assert flows._executor is not None  # the pool this is about
    copy = pickle.loads(pickle.dumps(flows))
    a, _ = flows.step(state, load)
    b, _ = copy.step(state, load)
    assert _same(_host(a), _host(b))
