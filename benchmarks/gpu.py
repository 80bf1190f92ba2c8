"""Aggregate env steps per second of the batched vector env on the numpy backend and on torch
(CPU, and CUDA when torch sees a device), for B = 1, 64, 512, 4096 pumps (as memory and
``--max-seconds`` allow), for case II (projection scheme with convection), case V
(quasi-steady Stokes, direct solve) and the gear pump, with the floating-point rate the step
achieves against the device's measured matrix-multiply peak. Medians over repeats; set-up and
the first (warm-up) step excluded; random actions.

The floating-point operations of one env step are counted on the torch backend (CPU) with
``torch.utils.flop_counter.FlopCounterMode``: the matrix products (mm, bmm, ...) and, added
here, the triangular solves (n^2 k per solve of k right sides). Elementwise work (BDF sums,
envelopes, the convection kernel's pointwise products, reductions) is not counted, so the
rates are lower bounds. The count is taken at B = 1 and 2 with constant actions and is affine
in B (checked at B = 4: ``flop_count_check``); the numpy rate uses the same count (the same
algorithm) except where torch has dense stand-ins for numpy's sparse matrices, on the gear's
curved mesh: its 2D weak divergence factors (numpy: sparse products, counted at 2 nnz per
column) and its x3-mode solves (torch: dense inverses; numpy: one sparse LU, counted at
2 nnz(L + U) per right side). The NumPy step runs ``DEFAULT_THREADS`` batch threads with
single-threaded BLAS; its peak is measured the same way (that many products at once).

    python benchmarks/gpu.py [--cases II V gear] [--batches 1 64 512 4096] [--steps 4]
                             [--repeats 3] [--backends numpy torch-cpu torch-cuda]
                             [--dtype float64] [--max-seconds 120] [--out FILE.json]
    python benchmarks/gpu.py ... [--profile II 16] [--profile-steps 4]

JSON: ``machine``; ``cases`` (each case's env, its flop count per env step and, for case V,
the analytic count as a cross-check); ``backends[backend]`` with ``matmul_peak_gflops`` and
``cases[case]["batches"][B]``: one record per run (``case``, ``backend``, ``B``,
``env_steps_per_s``, ``fluid_steps_per_env_step``, ``gflops``, ``fraction_of_peak``, ...) or
``{"skipped": why}``. ``--profile CASE B``: torch.profiler of ``--profile-steps`` torch-CPU
env steps of CASE at B after the timings (after a warm-up step), with labelled regions (fluid
step, convection, solves, FCM); the operator table goes to stderr, the regions and top
operators into the JSON (``profile``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401
import solvers.backend as backend_mod
from solvers.sem.fast_diag import ModeSolver
from solvers.sem.navier_stokes import DEFAULT_THREADS
from solvers.sem.operators import Operators

CASES = {"II": ("PeristalticPump-v1", {"case": "II"},
                "II (projection scheme with convection, reduced)"),
         "V": ("PeristalticPump-v1", {"case": "V"}, "V (quasi-steady Stokes, direct solve)"),
         "gear": ("GearPump-v1", {}, "gear (lobed channel, projection scheme)")}
NOT_COUNTED = ("elementwise work (BDF sums, envelopes, traps, the convection kernel's pointwise "
               "products, reductions) is not counted: only the matrix products "
               "(FlopCounterMode) and the triangular solves")
PROJECTED_FACTOR = 8.0  # skip a batch projected (linearly in B) past this many --max-seconds


def quasi_steady_flops(ops: Operators, B: int, n_particles: int) -> float:
    """Floating-point operations of one quasi-steady step of B pumps, counted from the
    operator sizes: the direct Stokes solve (two fast-diagonalised Helmholtz solves, D, D^T,
    two triangular solves with the dense Schur factor) and the FCM spreading and averaging
    products (envelopes, traps and the rest are below 5 %)."""
    nx, ny, nz = (o.n_free for o in (*ops.tensor, ops.oz))
    px, py, pz = (o.n_p for o in (*ops.tensor, ops.oz))

    def k3(m, a, b, c, ao, bo, co):  # kron3_apply of (m, a, b, c) to (m, ao, bo, co)
        return 2 * m * (a * b * c * co + a * b * co * bo + a * bo * co * ao)

    n_p = px * py * pz
    helm = 2 * 2 * k3(3 * B, nx, ny, nz, nx, ny, nz)
    div = 3 * k3(B, nx, ny, nz, px, py, pz) + 3 * k3(B, px, py, pz, nx, ny, nz)
    schur = 2 * n_p * n_p * B
    n2, nzf = ops.shape_u
    fcm = 2 * 2 * B * 3 * n2 * 4 * n_particles * nzf
    return float(helm + div + schur + fcm)


def _torch_device(backend: str) -> str:
    return "cuda" if backend == "torch-cuda" else "cpu"


def _sync(backend: str):
    if backend == "torch-cuda":
        import torch

        return torch.cuda.synchronize
    return lambda: None


def make_env(case: str, backend: str, B: int, dtype: str):
    env_id, kw, _ = CASES[case]
    kw = dict(kw)
    if backend != "numpy":
        kw.update(backend="torch", device=_torch_device(backend), dtype=dtype)
    return gym.make_vec(env_id, num_envs=B, max_episode_steps=None, **kw)


def matmul_peak(backend: str, dtype: str = "float64", n: int = 2048, repeats: int = 5,
                threads: int = 1) -> float:
    """Matrix-multiply rate (flop/s) of the backend's device in ``dtype``, median over
    repeats. numpy with ``threads`` > 1: that many products at once in parallel threads, BLAS
    single-threaded in each (how the batched numpy step runs its parts)."""
    if backend == "numpy":
        from concurrent.futures import ThreadPoolExecutor

        from threadpoolctl import threadpool_limits

        a, b = np.random.default_rng(0).standard_normal((2, n, n)).astype(dtype)
        pool = ThreadPoolExecutor(threads)

        def mm():
            if threads == 1:
                return a @ b
            with threadpool_limits(limits=1, user_api="blas"):
                return list(pool.map(lambda _: a @ b, range(threads)))
    else:
        import torch

        a, b = torch.randn(2, n, n, dtype=getattr(torch, dtype), device=_torch_device(backend))
        mm = lambda: a @ b  # noqa: E731
    sync = _sync(backend)
    mm()
    sync()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        mm()
        sync()
        ts.append(time.perf_counter() - t0)
    return threads * 2 * n**3 / float(np.median(ts))


def _dense_stand_ins(roots) -> dict:
    """Storage address -> (what, sparse/dense flop ratio) of the dense torch matrices that stand
    in for numpy's sparse ones (curved meshes): the 2D weak divergence factors
    (``Operators.on_converted``: sparse products on numpy, 2 nnz per column) and the x3-mode
    inverses (``ModeSolver.on_converted``: one sparse LU on numpy, 2 nnz(L + U) per column);
    found among the project's objects reachable from ``roots``."""
    import scipy.sparse as sp

    from solvers.sem.operators import Operators

    out, seen, todo = {}, set(), list(roots)
    while todo:  # the project's objects reachable from ``root``
        obj = todo.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(obj, dict):
            todo.extend(obj.values())
            continue
        if isinstance(obj, list | tuple):
            todo.extend(obj)
            continue
        if not type(obj).__module__.startswith(("solvers", "micropump_env")):
            continue
        todo.extend(getattr(obj, "__dict__", {}).values())
        if isinstance(obj, Operators) and getattr(obj, "_div2", None) is not None:
            for M, S in zip(obj._div2, (obj.o2.Dx, obj.o2.Dy, obj.o2.J), strict=True):
                if sp.issparse(S):
                    out[M.untyped_storage().data_ptr()] = (
                        "divergence factors", S.nnz / (S.shape[0] * S.shape[1]))
        elif isinstance(obj, ModeSolver) and getattr(obj, "inv", None) is not None:
            nk, n, _ = obj.inv.shape
            out[obj.inv.untyped_storage().data_ptr()] = (
                "x3-mode inverses", (obj.lu.L.nnz + obj.lu.U.nnz) / (nk * n * n))
    return out


def _flops_in_step(case: str, B: int, dtype: str, steps: int = 2) -> dict:
    """Counted flops of one env step of B pumps on torch (CPU), constant mid-range actions,
    after a warm-up step: the FlopCounterMode total (with triangular solves), and the products
    with dense stand-ins of numpy's sparse matrices (``_dense_stand_ins``): their dense flops
    and what numpy's sparse products spend instead."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import FlopCounterMode

    def tri_flop(a_shape, b_shape, *args, out_shape=None, left=True, **kwargs) -> int:
        n = a_shape[-1]
        return int(np.prod(out_shape)) * n  # n^2 per right side (k = numel / n of them)

    env = make_env(case, "torch-cpu", B, dtype)
    env.reset(seed=0)
    sp = env.action_space
    act = np.asarray((sp.low + sp.high) / 2, dtype=sp.dtype)
    env.step(act)
    stand_ins = _dense_stand_ins([env.unwrapped, backend_mod._CONVERTED])
    subst: dict = {}

    class StandIns(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.overloadpacket in (torch.ops.aten.mm, torch.ops.aten.bmm):
                a, b = args[0], args[1]
                for t in (a, b):
                    hit = stand_ins.get(t.untyped_storage().data_ptr())
                    if hit is not None:
                        dense = 2 * int(np.prod(a.shape)) * b.shape[-1]
                        d = subst.setdefault(hit[0], {"dense": 0.0, "sparse": 0.0})
                        d["dense"] += dense / steps
                        d["sparse"] += dense * hit[1] / steps
                        break
            return func(*args, **(kwargs or {}))

    with FlopCounterMode(display=False, custom_mapping={
            torch.ops.aten.linalg_solve_triangular: tri_flop}) as fc, StandIns():
        subs = [env.step(act)[4].get("substeps", 0) for _ in range(steps)]
    by_op = {str(k): v / steps for k, v in fc.get_flop_counts()["Global"].items()}
    base = env.unwrapped
    total = fc.get_total_flops() / steps
    out = {"total": total, "by_op": by_op, "subst": subst,
           "numpy": total - sum(d["dense"] - d["sparse"] for d in subst.values()),
           "n_sub": base.control.n_sub, "substeps_mean": float(np.mean(subs)),
           "ops": base.pump.ops, "n_particles": base.pump.sim.n}
    env.close()
    return out


def flop_count(case: str, dtype: str) -> dict:
    """Flops per env step as ``fixed + per_pump * B`` (counted at B = 1, 2; checked at 4), for
    the torch algorithm and for numpy's (the same, but with sparse products where torch has
    dense stand-ins: the gear)."""
    c1, c2, c4 = (_flops_in_step(case, B, dtype) for B in (1, 2, 4))

    def affine(key):
        per = c2[key] - c1[key]
        return {"fixed": c1[key] - per, "per_pump": per}

    torch_fit = affine("total")
    res = {"counter": "torch.utils.flop_counter.FlopCounterMode on torch (CPU), one env step "
                      "with constant mid-range actions after a warm-up step, at B = 1, 2; "
                      "plus aten.linalg_solve_triangular at n^2 per right side",
           "not_counted": NOT_COUNTED,
           "fluid_steps_per_env_step": c1["n_sub"],
           "substeps_mean": c2["substeps_mean"],
           "torch": torch_fit, "numpy": affine("numpy"),
           "by_op_per_pump": {k: c2["by_op"].get(k, 0.0) - c1["by_op"].get(k, 0.0)
                              for k in c2["by_op"]},
           "flop_count_check": {"B": 4, "counted": c4["total"],
                                "affine": torch_fit["fixed"] + 4 * torch_fit["per_pump"]}}
    if c2["subst"]:
        res["dense_on_torch_sparse_on_numpy_per_pump"] = {
            what: {k: d[k] - c1["subst"].get(what, {}).get(k, 0.0) for k in d}
            for what, d in c2["subst"].items()}
    if case == "V":
        res["analytic_per_pump"] = quasi_steady_flops(c1["ops"], 1, c1["n_particles"]) \
            * c1["n_sub"]
    return res


def rate(case: str, backend: str, B: int, steps: int, repeats: int, dtype: str) -> dict:
    """Aggregate env steps/s of ``gym.make_vec(case, num_envs=B)`` on ``backend``."""
    sync = _sync(backend)
    t0 = time.perf_counter()
    env = make_env(case, backend, B, dtype)
    env.reset(seed=0)
    env.action_space.seed(0)
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    env.step(env.action_space.sample())  # warm-up
    sync()
    warm = time.perf_counter() - t0
    ts, subs = [], []
    for _ in range(repeats):
        acts = [env.action_space.sample() for _ in range(steps)]
        t0 = time.perf_counter()
        for a in acts:
            subs.append(env.step(a)[4].get("substeps", 0))
        sync()
        ts.append(time.perf_counter() - t0)
    n_sub = env.unwrapped.control.n_sub
    env.close()
    dt = float(np.median(ts))
    return {"case": case, "backend": backend, "B": B, "env_steps_per_s": B * steps / dt,
            "fluid_steps_per_env_step": n_sub, "substeps_mean": float(np.mean(subs)),
            "seconds_per_repeat": ts,
            "setup_s": setup, "warmup_step_s": warm}


def _profile_regions() -> list:
    """(owner, attribute, label) of the functions ``profile`` labels (inclusive times)."""
    import solvers.sem.kernels_torch as kt
    from solvers.fcm.coupling import BatchFCMSimulation
    from solvers.sem.fast_diag import HelmholtzSolver, PressureSolver
    from solvers.sem.navier_stokes import BatchNavierStokes

    return [(BatchNavierStokes, "step", "fluid step"),
            (BatchNavierStokes, "begin", "fluid step (arithmetic)"),
            (BatchNavierStokes, "settle", "fluid step (checks)"),
            (kt, "convective_load", "convection (kernels_torch)"),
            (HelmholtzSolver, "solve", "Helmholtz solves"),
            (PressureSolver, "solve", "pressure solves"),
            (Operators, "divergence", "divergence D"),
            (Operators, "divergence_T", "gradient D^T"),
            (BatchFCMSimulation, "_envelopes", "FCM envelopes"),
            (BatchFCMSimulation, "_spread", "FCM spreading"),
            (BatchFCMSimulation, "_averages", "FCM averaging")]


def profile(case: str, B: int, steps: int, dtype: str, top: int = 15) -> dict:
    """torch.profiler (CPU) of ``steps`` torch-CPU env steps of ``case`` at ``B``."""
    import torch
    from torch.profiler import ProfilerActivity, record_function
    from torch.profiler import profile as tprofile

    env = make_env(case, "torch-cpu", B, dtype)
    env.reset(seed=0)
    env.action_space.seed(0)
    env.step(env.action_space.sample())
    t0 = time.perf_counter()
    for a in [env.action_space.sample() for _ in range(steps)]:
        env.step(a)
    plain = time.perf_counter() - t0
    acts = [env.action_space.sample() for _ in range(steps)]
    saved = []
    for owner, name, label in _profile_regions():  # labelled regions (restored below)
        fn = owner.__dict__[name]
        saved.append((owner, name, fn))

        def labelled(*args, _fn=fn, _label=label, **kw):
            with record_function(_label):
                return _fn(*args, **kw)

        setattr(owner, name, labelled)
    try:
        t0 = time.perf_counter()
        with tprofile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            for a in acts:
                with record_function("env step"):
                    env.step(a)
        wall = time.perf_counter() - t0
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)
    env.close()
    ka = prof.key_averages()
    regions = {e.key: e for e in ka if e.key in {r[2] for r in _profile_regions()} | {"env step"}}
    step_total = regions["env step"].cpu_time_total
    print(ka.table(sort_by="self_cpu_time_total", row_limit=30), file=sys.stderr)
    total = sum(e.self_cpu_time_total for e in ka if e.key not in regions)

    def rows(averages, n):
        return [{"op": e.key, **({"input_shapes": e.input_shapes} if e.input_shapes else {}),
                 "calls": e.count, "self_cpu_s": e.self_cpu_time_total / 1e6,
                 "fraction": e.self_cpu_time_total / total}
                for e in sorted(averages, key=lambda e: e.self_cpu_time_total, reverse=True)[:n]]

    shapes = prof.key_averages(group_by_input_shape=True)
    return {"case": case, "backend": "torch-cpu", "B": B, "steps": steps,
            "torch_threads": torch.get_num_threads(), "wall_s_unprofiled": plain,
            "wall_s_profiled": wall, "env_step_s_profiled": step_total / 1e6,
            "torch_ops_self_s_total": total / 1e6,
            "regions": {k: {"calls": e.count, "cpu_s": e.cpu_time_total / 1e6,
                            "fraction_of_env_step": e.cpu_time_total / step_total}
                        for k, e in regions.items()},
            "top_self_cpu": rows([e for e in ka if e.key not in regions], top),
            "top_by_input_shape": rows([e for e in shapes if e.key not in regions], top)}


def machine_info() -> dict:
    info = machine()
    try:
        with open("/proc/cpuinfo") as f:
            info["cpu_model"] = next((ln.split(":", 1)[1].strip() for ln in f
                                      if ln.startswith("model name")), None)
    except OSError:
        pass
    info["load_average_1_5_15"] = list(os.getloadavg())
    info["threads_env"] = {k: os.environ.get(k) for k in (
        "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}
    try:
        import torch

        have_cuda = torch.cuda.is_available()
        info.update(torch=torch.__version__, torch_threads=torch.get_num_threads(),
                    cuda=torch.cuda.get_device_name(0) if have_cuda else None)
    except ImportError:
        info.update(torch=None, cuda=None)
    return info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 512, 4096])
    ap.add_argument("--steps", type=int, default=4, help="env steps timed per repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--backends", nargs="*", default=["numpy", "torch-cpu", "torch-cuda"],
                    help="none: no timings (with --profile, the profile alone)")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"],
                    help="torch backends' dtype (numpy is float64); also the peak's")
    ap.add_argument("--max-seconds", type=float, default=120.0,
                    help="skip larger batches of a case and backend once one (set-up, warm-up "
                         f"and repeats) took longer, or is projected linearly in B to take "
                         f"more than {PROJECTED_FACTOR:g}x this")
    ap.add_argument("--profile", nargs=2, metavar=("CASE", "B"),
                    help="also profile --profile-steps torch-CPU env steps of CASE at B "
                         "(torch.profiler, after the timings; JSON key 'profile')")
    ap.add_argument("--profile-steps", type=int, default=4)
    ap.add_argument("--out", help="also write the JSON here")
    a = ap.parse_args()
    if a.profile and a.profile[0] not in CASES:
        ap.error(f"--profile: CASE must be one of {', '.join(CASES)}")
    info = machine_info()
    result = {"machine": info, "steps": a.steps, "repeats": a.repeats, "dtype": a.dtype,
              "max_seconds": a.max_seconds, "not_on_torch": {}, "cases": {}, "backends": {}}
    counts = {}
    if info["torch"] is not None and a.backends:
        for case in a.cases:
            counts[case] = flop_count(case, a.dtype)
            result["cases"][case] = {"env_id": CASES[case][0], "kwargs": CASES[case][1],
                                     "description": CASES[case][2],
                                     "flops_per_env_step": counts[case]}
    for backend in a.backends:
        if backend != "numpy" and info["torch"] is None:
            result["backends"][backend] = {"skipped": "torch is not installed"}
            continue
        if backend == "torch-cuda" and info["cuda"] is None:
            result["backends"][backend] = {"skipped": "no CUDA device"}
            continue
        threads = DEFAULT_THREADS if backend == "numpy" else info.get("torch_threads", 1)
        peak = matmul_peak(backend, "float64" if backend == "numpy" else a.dtype,
                           threads=threads if backend == "numpy" else 1)
        per_case = {}
        for case in a.cases:
            rows: dict = {}
            last, stop = None, None
            for B in a.batches:
                if stop is None and last is not None:
                    (B0, took) = last
                    if took > a.max_seconds or took * B / B0 > PROJECTED_FACTOR * a.max_seconds:
                        stop = f"time cap: B = {B0} took {took:.0f} s (--max-seconds " \
                               f"{a.max_seconds:g})"
                if stop is not None:
                    rows[str(B)] = {"skipped": stop}
                    continue
                t0 = time.perf_counter()
                try:
                    r = rate(case, backend, B, a.steps, a.repeats, a.dtype)
                except (MemoryError, RuntimeError) as exc:  # CUDA out of memory, or a budget
                    rows[str(B)] = {"skipped": f"{type(exc).__name__}: {str(exc)[:200]}"}
                    stop = f"after {type(exc).__name__} at B = {B}"
                    if backend == "torch-cuda":
                        import torch

                        torch.cuda.empty_cache()
                    continue
                last = (B, time.perf_counter() - t0)
                if case in counts:
                    fit = counts[case]["numpy" if backend == "numpy" else "torch"]
                    flops = fit["fixed"] + fit["per_pump"] * B
                    r["flops_per_env_step"] = flops
                    if case == "V":
                        r["analytic_flops_per_env_step"] = counts[case]["analytic_per_pump"] * B
                    r["gflops"] = flops * r["env_steps_per_s"] / B / 1e9
                    r["fraction_of_peak"] = r["gflops"] * 1e9 / peak
                rows[str(B)] = r
            per_case[case] = {"batches": rows}
        result["backends"][backend] = {
            "matmul_peak_gflops": peak / 1e9,
            "threads": (f"{threads} batch threads, BLAS single-threaded in each (numpy's "
                        "batched step and its peak)" if backend == "numpy" else
                        f"{threads} torch intra-op threads" if backend == "torch-cpu" else
                        "the CUDA device"),
            "cases": per_case}
    if a.profile and info["torch"] is not None:
        result["profile"] = profile(a.profile[0], int(a.profile[1]), a.profile_steps, a.dtype)
    result["machine"]["load_average_1_5_15_end"] = list(os.getloadavg())
    emit(result, a.out)


if __name__ == "__main__":
    main()
