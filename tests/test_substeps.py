"""Robust time stepping: no action inside the action box ends an episode through the CFL limit
(the fluid sub-steps instead, ``solvers.sem.navier_stokes``), the same alone as in a batch."""

import os
import sys

import gymnasium as gym
import numpy as np
import pytest

import micropump_env  # noqa: F401

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks"))
from bang_bang import HOLD, bang_bang  # noqa: E402


def test_probe_bang_bang_actions_end_no_episode():
    # the probe: random +-1 actions held 4 steps ended 6 of 16 case-II episodes after 5-33
    # steps with a CFLError; here 8 episodes of 36 steps (docs/solver.md: 64 full episodes)
    res = bang_bang("PeristalticPump-v1", 8, seed=0, steps=36, case="II")
    assert res["terminations"] == 0, res["reasons"]
    assert res["control_steps_sub_stepped"] > 0  # the probe does reach the limit
    assert res["fluid_steps_taken_max"] > res["fluid_steps_nominal"]


def test_sub_stepped_episode_is_the_same_alone_and_in_a_batch():
    # episode 2 of the bang-bang stream: in a batch of 4 and alone, to 1e-12
    steps, b = 24, 2
    rngs = [np.random.default_rng(b0) for b0 in range(4)]
    venv = gym.make_vec("PeristalticPump-v1", num_envs=4, vectorization_mode="vector_entry_point")
    env = gym.make("PeristalticPump-v1")
    venv.reset(seed=0)
    env.reset(seed=b)
    shape = env.action_space.shape
    cut = 0
    for k in range(steps):
        if k % HOLD == 0:
            act = np.stack([r.choice([-1.0, 1.0], size=shape) for r in rngs]).astype(np.float32)
        _, rv, tv, _, iv = venv.step(act)
        _, r, t, _, i = env.step(act[b])
        assert not tv.any() and not t
        assert i["substeps"] == iv["substeps"][b]
        cut += i["substeps"] > env.unwrapped.n_sub
        assert r == pytest.approx(rv[b], rel=1e-12, abs=1e-14)
    assert cut > 0
    venv.close()
    env.close()


def test_a_flow_without_convection_is_never_cut():
    """The CFL limit is the explicit convection's: a flow stepped without it (Stokes with
    inertia, ``convection=False``) takes whole steps at any speed, and matches the same flow
    stepped with a smaller cfl_max."""
    from solvers.sem import box_mesh
    from solvers.sem.navier_stokes import NavierStokes

    mesh = box_mesh((4.0, 2.0, 2.0), (2, 2, 2), 4)
    flows = [NavierStokes(mesh, nu=1.0, dt=0.5, forcing=(1e4, 0.0, 0.0), convection=False,
                          cfl_max=c) for c in (0.5, 0.01)]
    for _ in range(4):
        for ns in flows:
            ns.step()
            assert ns.substeps == 1
    assert np.abs(flows[0].u).max() * 0.5 / 0.05 > 1.0  # the speed would cut a convected step
    np.testing.assert_array_equal(flows[0].u, flows[1].u)


def test_cut_steps_in_thread_parts_keep_every_part():
    """A step that needs the general path (here a cut: a CFL limit below the flow's) after
    steps of the one-pass path, its batch split into parts in threads: every part's rows are
    written (the parts write rows of the same arrays; a state array kept read-only must not
    turn those writes into copies that overwrite each other), the same as without threads."""
    from solvers.sem import box_mesh
    from solvers.sem.navier_stokes import BatchNavierStokes

    mesh = box_mesh((4.0, 2.0, 2.0), (2, 2, 2), 4)
    rng = np.random.default_rng(0)
    load = rng.standard_normal((4, *BatchNavierStokes(mesh, 1.0, 0.01).shape_u)) * 0.2
    runs = []
    for threads in (1, 2):
        flows = BatchNavierStokes(mesh, nu=1.0, dt=0.01, batch=4, threads=threads)
        state = flows.rest()
        for _ in range(3):  # the one-pass path: whole steps (CFL about 0.05)
            state, failed = flows.step(state, load=load)
            assert not failed.any()
        flows.cfl_max = 0.01  # every flow must now cut its step: the general path
        before = state
        u_before = np.array(before.u)
        state, failed = flows.step(state, load=load)
        assert not failed.any()
        assert (state.substeps > 1).all()
        # the state the step started from is a value: left as it was
        np.testing.assert_array_equal(before.u, u_before)
        assert (before.substeps == 1).all()
        runs.append(state.u.copy())
    np.testing.assert_array_equal(runs[0], runs[1])
