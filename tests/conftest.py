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
"""

import os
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
