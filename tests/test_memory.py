"""The memory estimate (``solvers.sem.memory``): every entry point refuses a mesh that does not
fit before allocating it, with one line naming the mesh, the estimate and the available memory;
the estimate agrees with the measured peak memory of real runs; normal meshes still build."""

import json
import os
import subprocess
import sys
import textwrap
import time
from collections import OrderedDict

import gymnasium as gym
import numpy as np
import pytest

import micropump_env  # noqa: F401  (registers the environments)
import solvers.sem.stokes as stokes_module
from micropump_env.cli import main
from solvers.sem import (
    BatchNavierStokes,
    MeshTooLargeError,
    Operators,
    StokesSolver,
    box_mesh,
    check_memory,
    estimate_bytes,
    lobed_mesh,
    memory_terms,
)
from solvers.sem.memory import MEMORY_LIMIT_ENV, available_bytes, memory_limit

HUGE = [1000, 1000, 1000]


@pytest.fixture(autouse=True)
def no_limit_override(monkeypatch):
    """The machine's own limit unless a test sets one."""
    monkeypatch.delenv(MEMORY_LIMIT_ENV, raising=False)


def assert_refusal(msg: str, mesh: str) -> None:
    assert "\n" not in msg
    assert mesh in msg
    assert "GiB" in msg and "needs an estimated" in msg
    assert "available on this machine" in msg
    assert "lower" in msg


# -- (a) every entry point refuses the mesh, at once ------------------------------------------
def test_gym_make_refuses_huge_mesh_quickly():
    t0 = time.perf_counter()
    with pytest.raises(MeshTooLargeError) as info:
        gym.make("PeristalticPump-v1", elements=HUGE)
    assert time.perf_counter() - t0 < 5.0
    exc = info.value
    assert isinstance(exc, ValueError) and isinstance(exc, MemoryError)
    assert_refusal(str(exc), "mesh 1000 x 1000 x 1000 elements (1,000,000,000), N=4")
    assert "element counts (elements)" in str(exc)
    assert exc.estimate > exc.limit > 0
    assert exc.estimate == estimate_bytes(HUGE, 4)


def test_pumps_and_meshes_refuse_huge_meshes():
    from micropump_env.pumps import GearPump, PeristalticPump

    with pytest.raises(MeshTooLargeError, match="1000 x 1000 x 1000"):
        PeristalticPump(elements=HUGE, P=100.0)
    with pytest.raises(MeshTooLargeError, match="N=40"):
        GearPump(N=40)
    with pytest.raises(MeshTooLargeError, match="raise h1"):
        lobed_mesh(h1=1e-9)  # refused before the 1D column breakpoints are made
    with pytest.raises(MeshTooLargeError, match="lower the element counts"):
        box_mesh(elements=(10**9, 1, 1))


def test_cli_optimize_refuses_huge_mesh(tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["optimize", "cmaes", "--env-kwargs", json.dumps({"elements": HUGE}),
               "--budget", "2", "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("micropump: error: mesh 1000 x 1000 x 1000 elements")
    assert_refusal(err, "N=4")
    assert not out.exists()  # the output folder (and its lock) is not left behind


def test_cli_validate_refuses_huge_duct(capsys):
    assert main(["validate", "poiseuille", "--elements", "2000", "2000"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert_refusal(err, "mesh 1 x 2000 x 2000 elements")


def test_batch_refuses_too_many_flows():
    ops = Operators(box_mesh())
    with pytest.raises(MeshTooLargeError, match=r"^1000000 flows on the mesh 12 x 3 x 2") as info:
        BatchNavierStokes(ops, 1.0, 1e-3, 10**6)
    assert "lower the batch" in str(info.value)


def test_dense_stokes_factor_checked(monkeypatch):
    # an empty factor cache of this test's own: a factor of this (mesh, nu, h2) cached by an
    # earlier test (case V's pump: the reduced box, nu = 1000, h2 = 0) is reused without a
    # check, as it allocates nothing; the other tests' cache is left as it was
    monkeypatch.setattr(stokes_module, "_FACTORS", OrderedDict())
    ops = Operators(box_mesh())  # the reduced channel: n_p = 1944, a 30 MB factor
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "20M")
    with pytest.raises(MeshTooLargeError, match=r"dense Stokes factor \(n_p = 1,944") as info:
        StokesSolver(ops, 1000.0, 0.0, method="direct")
    assert f"{MEMORY_LIMIT_ENV}=20M" in str(info.value)
    assert "method='pcg'" in str(info.value)
    assert StokesSolver(ops, 1000.0, 0.0).method == "pcg"  # auto: the iteration instead
    # once built (here without the limit), the cached factor needs no new memory: not refused
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "off")
    built = StokesSolver(ops, 1000.0, 0.0, method="direct").factor
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "20M")
    assert StokesSolver(ops, 1000.0, 0.0, method="direct").factor is built


# -- the limit and its override ----------------------------------------------------------------
@pytest.mark.parametrize("text, expected", [("8G", 8 * 2**30), ("8GiB", 8 * 2**30),
                                            ("512M", 512 * 2**20), ("1e9", 10**9),
                                            ("1.5k", 1536), ("off", None), ("inf", None)])
def test_limit_override(monkeypatch, text, expected):
    monkeypatch.setenv(MEMORY_LIMIT_ENV, text)
    assert memory_limit()[0] == expected


@pytest.mark.parametrize("text", ["x", "-1", "0", "G", "8Q"])
def test_limit_override_refuses_nonsense(monkeypatch, text):
    monkeypatch.setenv(MEMORY_LIMIT_ENV, text)
    with pytest.raises(ValueError, match=MEMORY_LIMIT_ENV):
        memory_limit()


def test_override_refuses_and_turns_off(monkeypatch):
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "1M")
    with pytest.raises(MeshTooLargeError, match=f"{MEMORY_LIMIT_ENV}=1M"):
        box_mesh()
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "off")  # the check alone, nothing allocated
    assert check_memory(HUGE, 4) == estimate_bytes(HUGE, 4)


def test_available_memory_and_terms():
    assert 0 < available_bytes() < 2**62
    limit, source = memory_limit()
    assert 0 < limit < available_bytes() and "available on this machine" in source
    t = memory_terms((12, 3, 2), 4, scheme="quasi_steady")
    assert set(t) == {"mesh", "operators", "factorizations", "flows", "dense_stokes"}
    assert t["dense_stokes"] > 8 * 1944**2  # the factor and its build
    assert memory_terms((12, 3, 2), 4)["dense_stokes"] == 0  # scheme not known: not counted
    assert memory_terms((12, 3, 2), 4, batch=8)["flows"] == 8 * t["flows"]
    # the paper preset's factor exceeds DIRECT_STOKES_MAX_BYTES: PCG, no dense part
    assert memory_terms((12, 3, 2), 6, scheme="quasi_steady")["dense_stokes"] == 0
    assert estimate_bytes(72, 4) == estimate_bytes((4, 4, 5), 4)  # a total: taken as a cube
    assert estimate_bytes((12, 4, 2), 6, curved=True) > estimate_bytes((12, 4, 2), 6)


# -- (b) the estimate against the measured peak -------------------------------------------------
# The peak is VmHWM of /proc/self/status (this process's own address space), reset after the
# warm-up where the kernel allows it. Not ru_maxrss: Linux keeps it across execve, and a
# subprocess starts as a (v)fork of the pytest process, so ru_maxrss was at least the test
# process's own peak (1 GB and more after the earlier test files), not the probe's.
PROBE = textwrap.dedent("""
    import json, sys
    from solvers.sem import NavierStokes, box_mesh, estimate_bytes

    def status(key):
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))

    elements, N, scheme, nu = json.loads(sys.argv[1])
    # warm-up: the numba kernel and the libraries' first calls are not the mesh's memory
    NavierStokes(box_mesh((4.0, 2.0, 2.0), (2, 1, 1), 2), nu, 1e-3, forcing=(1.0, 0, 0),
                 scheme=scheme).run(2)
    r0 = status("VmRSS")
    try:  # reset VmHWM to the RSS now (Linux >= 4.0): the peak of the measured part only
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass  # VmHWM since the start: the warm-up's peak is about r0
    ns = NavierStokes(box_mesh((24.0, 6.0, 4.0), elements, N), nu, 1e-3, forcing=(1.0, 0, 0),
                      scheme=scheme)
    ns.run(3)
    peak = status("VmHWM")
    print(json.dumps({"measured": peak - r0,
                      "estimate": estimate_bytes(elements, N, scheme=scheme)}))
""")


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs /proc")
@pytest.mark.parametrize("config", [
    ((48, 12, 8), 4, "projection", 1.0),  # ~130 MB: fields, operators
    ((12, 3, 2), 4, "quasi_steady", 1000.0),  # case V's mesh: ~130 MB, the dense factor
])
def test_estimate_matches_measured_peak(config):
    run = subprocess.run([sys.executable, "-c", PROBE, json.dumps(config)], capture_output=True,
                         text=True, timeout=120, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr
    res = json.loads(run.stdout.strip().splitlines()[-1])
    ratio = res["estimate"] / res["measured"]
    assert 0.8 <= ratio <= 2.5, res  # never a large under-estimate, within about 2


# -- (c) normal meshes still build ---------------------------------------------------------------
def test_reduced_preset_env_builds():
    env = gym.make("PeristalticPump-v1", case="II")
    obs, _ = env.reset(seed=0)
    assert np.all(np.isfinite(obs))
    env.close()
    m = lobed_mesh(N=4)  # the gear channel's reduced mesh
    assert m.n_elements == 12 * 4 * 2


def test_error_pickles_whole():
    import pickle

    try:
        check_memory(HUGE, 4)
    except MeshTooLargeError as exc:
        back = pickle.loads(pickle.dumps(exc))
        assert (str(back), back.estimate, back.limit) == (str(exc), exc.estimate, exc.limit)
    else:
        pytest.fail("not refused")


def test_vector_env_refuses_huge_batch():
    with pytest.raises(MeshTooLargeError, match=r"^1000000 flows on the mesh 12 x 3 x 2"):
        gym.make_vec("PeristalticPump-v1", num_envs=10**6,
                     vectorization_mode="vector_entry_point")
