"""Hermetic tests: every cache and output in temporary folders, nothing written into the
checkout or the home folder.

- the calibration cache (``MICROPUMP_CACHE``) and matplotlib's cache (``MPLCONFIGDIR``) go to a
  temporary folder of the session;
- numba's compiled kernels go to a folder under the system's temporary directory, shared by
  test sessions so that the kernels compile once (``NUMBA_CACHE_DIR``, set before numba loads);
- no bytecode files are written;
- a Ray instance a test leaves running is shut down after it (`no_ray_left_running`);
- BLAS runs single-threaded (``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS``): the tests start
  worker processes of their own, and threaded BLAS on an oversubscribed 2-core machine ran the
  solver tests many times slower.

Shared fixtures for tests that need a real model folder but not a good model:
``tiny_env_kwargs`` (the cheapest case-II pump, ``TINY_ENV_KWARGS``) and ``tiny_ppo_run`` (a
PPO folder that ``agents.rl.train`` writes in a few seconds on it).
"""

import importlib.util
import os
import signal
import sys
import tempfile

import pytest

sys.dont_write_bytecode = True
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tempfile.gettempdir(),
                                                      "micropump-env-tests-numba"))


@pytest.fixture(scope="session", autouse=True)
def hermetic_caches(tmp_path_factory):
    """Point the calibration and matplotlib caches at a session temporary folder."""
    base = tmp_path_factory.mktemp("caches")
    saved = {k: os.environ.get(k) for k in ("MICROPUMP_CACHE", "MPLCONFIGDIR")}
    os.environ["MICROPUMP_CACHE"] = str(base / "micropump")
    os.environ["MPLCONFIGDIR"] = str(base / "matplotlib")
    yield base
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(autouse=True)
def no_ray_left_running(request):
    """A test that leaves a Ray instance connected in this worker (a training interrupted
    before ``ray.shutdown``) would make the next test's ``ray.init`` fail: the instance is
    shut down after it, and the test that left it is named on stderr."""
    yield
    ray = sys.modules.get("ray")
    if ray is not None and getattr(ray, "is_initialized", lambda: False)():
        print(f"\n{request.node.nodeid}: left a Ray instance running; shut down",
              file=sys.stderr)
        ray.shutdown()


# The cheapest configuration of PeristalticPump-v1 (case II) that the tests train on: spectral
# order N = 2 and 32 fluid steps per period instead of the reduced preset's N = 4 and 192. An
# episode of 64 control intervals took 0.15-0.2 s against 1.4-2.2 s (no episode of 30 under
# random actions ended early); P = 306.3 um^4/s^2 is the drive amplitude calibrated at this
# resolution (given: no calibration wait). For fixtures whose model folder only has to be a
# real one: the refusals they test do not depend on the flow's resolution.
TINY_ENV_KWARGS = {"N": 2, "steps_per_period": 32, "P": 306.3}


_NEEDS_TORCH = pytest.mark.skipif(importlib.util.find_spec("torch") is None,
                                  reason="torch is not installed")
# the backends a number-comparing test runs on: env/pump keyword arguments, the floating-point
# dtype, and the relative tolerance of an agreement between two computations on that backend
BACKENDS = [pytest.param({"name": "numpy", "dtype": "float64", "kwargs": {}, "rtol": 1e-10},
                         id="numpy"),
            pytest.param({"name": "torch", "dtype": "float64", "kwargs": {"backend": "torch"},
                          "rtol": 1e-10}, id="torch-float64", marks=_NEEDS_TORCH),
            pytest.param({"name": "torch", "dtype": "float32",
                          "kwargs": {"backend": "torch", "dtype": "float32"}, "rtol": 1e-4},
                         id="torch-float32", marks=_NEEDS_TORCH)]
BACKEND_IDS = [p.id for p in BACKENDS]


def pytest_generate_tests(metafunc) -> None:
    """A test that takes ``backend`` runs on every entry of ``BACKENDS``, or on those its
    ``backends`` mark names: ``@pytest.mark.backends("torch-float64", "torch-float32")`` for a
    comparison with numpy's numbers, ``@pytest.mark.backends("torch-float64")`` for a gradient
    against finite differences (float64 only)."""
    if "backend" not in metafunc.fixturenames:
        return
    mark = metafunc.definition.get_closest_marker("backends")
    ids = BACKEND_IDS if mark is None else list(mark.args)
    unknown = sorted(set(ids) - set(BACKEND_IDS))
    if unknown or not ids:
        raise pytest.UsageError(f"{metafunc.definition.nodeid}: backends{tuple(ids)}: "
                                f"name one or more of {BACKEND_IDS}")
    metafunc.parametrize("backend", [p for p in BACKENDS if p.id in ids], indirect=True)


@pytest.fixture
def backend(request) -> dict:
    """One backend of ``BACKENDS`` (all of them, or those the test's ``backends`` mark
    names): its ``name``, ``dtype``, ``kwargs`` for ``gym.make`` / the pumps, and ``rtol``, the
    agreement to expect between two computations on it."""
    return {**request.param, "kwargs": dict(request.param["kwargs"])}


@pytest.fixture
def gear_projection_on_torch() -> None:
    """Skips a test where the fluid refuses the torch backend for the gear's projection
    scheme (the gear's tests on torch need it)."""
    from micropump_env.pumps.gear import BatchGearPump
    from solvers.sem.thermal_flow import batch_fluid_stepper

    gear = BatchGearPump(1)
    ns = batch_fluid_stepper(gear.ops, gear.cfg.nu, gear.dt, 1)
    assert ns.scheme == "projection"
    try:
        ns.use_backend("torch")
    except ValueError as e:
        if "scheme" not in str(e):
            raise
        pytest.skip(f"BatchNavierStokes.use_backend refuses the projection scheme: {e}")


@pytest.fixture(scope="session")
def results_script():
    """``results_script(name)``: the module of the script ``results/NAME.py`` (the results
    store's tools are scripts, not package modules), loaded without writing bytecode into
    results/."""
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results")

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, os.path.join(root, f"{name}.py"))
        mod = importlib.util.module_from_spec(spec)
        dont_write, sys.dont_write_bytecode = sys.dont_write_bytecode, True
        try:
            spec.loader.exec_module(mod)
        finally:
            sys.dont_write_bytecode = dont_write
        return mod

    return load


@pytest.fixture(scope="session")
def tiny_env_kwargs() -> dict:
    """A copy of ``TINY_ENV_KWARGS`` (env kwargs of the cheapest case-II pump)."""
    return dict(TINY_ENV_KWARGS)


@pytest.fixture(scope="session")
def tiny_ppo_run(tmp_path_factory, tiny_env_kwargs):
    """A real stable-baselines3 PPO folder written by ``agents.rl.train``, as small as the
    training allows: 64 environment steps (one rollout of the default n_steps = 64), one
    environment stepped in-process, an evaluation (one episode) and a checkpoint every 32
    steps, on ``TINY_ENV_KWARGS``: model.zip, vecnormalize.pkl/.json, meta.json with its
    record, best/ with its record, checkpoints/ (32 and 64 steps) with theirs. Built once per
    test process; shared, so a test that changes it works on a copy."""
    pytest.importorskip("stable_baselines3")
    from agents.rl import train

    out = tmp_path_factory.mktemp("tiny_ppo") / "ppo"
    train("ppo", "PeristalticPump-v1", 64, str(out), n_envs=1, vec_env="dummy",
          env_kwargs=tiny_env_kwargs, eval_freq=32, n_eval=1)
    return out


def pytest_configure(config) -> None:
    """Registers the ``backends`` mark (``pytest_generate_tests``). Makes signals deliverable in
    every test process: a suite started as a background job of a non-interactive shell
    (``cmd &``, ``nohup``) inherits SIGINT ignored, and the commands keep an ignored signal
    ignored (``micropump_env.cli.contract.StopSignals``), so the tests that interrupt a command
    would wait for it to finish (a 5,000-evaluation search) instead."""
    config.addinivalue_line("markers", "backends(*ids): the entries of BACKENDS "
                            "(tests/conftest.py) that the test's backend fixture runs on")
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
