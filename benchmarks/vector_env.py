"""Throughput of the native batched vector environments against the single environment, on
this machine: aggregate env steps per second for B = 1, 8, 32, 64 pumps stepped in lockstep
(``gym.make_vec(id, num_envs=B)``), the single ``gym.make`` env in the same run, and
``speedup_32`` = batched B = 32 aggregate / single env, for case II (reduced), case V
(quasi-steady Stokes) and the gear pump; the quasi-steady Stokes step with the direct and the
PCG solve; memory per pump; the floating-point rate of the batched fluid step against a
measured matrix-multiply peak (one core's BLAS, times the threads). Medians over repeats,
single and batched timed in alternation; random actions; compile and set-up time excluded.

    python benchmarks/vector_env.py [--batches 1 8 32 64] [--steps 16] [--repeats 3]
                                    [--cases II V gear] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401
from solvers.sem import StokesSolver, box_mesh
from solvers.sem.operators import Operators

CASES = {"II": ("PeristalticPump-v1", {"case": "II"}),
         "V": ("PeristalticPump-v1", {"case": "V"}),
         "gear": ("GearPump-v1", {})}


def _timed(step, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return time.perf_counter() - t0


def case_rates(env_id: str, kw: dict, batches: list[int], steps: int, repeats: int) -> dict:
    """Steps per second of the single env and of the batched envs of every B, measured in
    alternation (each repeat times all of them), so that the ratios compare the same moments
    of the machine; medians over the repeats. Random actions; compile and set-up excluded."""
    single = gym.make(env_id, max_episode_steps=None, **kw)
    single.reset(seed=0)
    single.action_space.seed(0)
    single.step(single.action_space.sample())  # compile
    venvs = {}
    for B in batches:
        v = gym.make_vec(env_id, num_envs=B, max_episode_steps=None, **kw)
        v.reset(seed=0)
        v.action_space.seed(0)
        v.step(v.action_space.sample())
        venvs[B] = v
    # two single envs in two processes (Gymnasium's AsyncVectorEnv): the other way to use
    # both cores
    procs = gym.make_vec(env_id, num_envs=2, vectorization_mode="async",
                         max_episode_steps=None, **kw)
    procs.reset(seed=0)
    procs.action_space.seed(0)
    procs.step(procs.action_space.sample())
    pcg = None
    if kw.get("case") in ("IV", "V"):  # quasi-steady Stokes: also the iterative solve
        import solvers.sem.stokes as stokes

        budget = stokes.DIRECT_STOKES_MAX_BYTES
        stokes.DIRECT_STOKES_MAX_BYTES = 0  # the solver picks PCG when it is first built
        try:
            pcg = gym.make(env_id, max_episode_steps=None, **kw)
            pcg.reset(seed=0)
            pcg.step(pcg.action_space.sample())
        finally:
            stokes.DIRECT_STOKES_MAX_BYTES = budget
    n_single = max(2, steps // 2)
    rates: dict = {"single": [], "async_2": [], "pcg": [], **{B: [] for B in batches}}
    for _ in range(repeats):
        rates["single"].append(n_single / _timed(
            lambda: single.step(single.action_space.sample()), n_single))
        rates["async_2"].append(2 * n_single / _timed(
            lambda: procs.step(procs.action_space.sample()), n_single))
        if pcg is not None:
            rates["pcg"].append(n_single / _timed(
                lambda: pcg.step(pcg.action_space.sample()), n_single))
        for B, v in venvs.items():
            rates[B].append(B * steps / _timed(lambda v=v: v.step(v.action_space.sample()),
                                               steps))
    procs.close()
    out = {"single_steps_per_s": float(np.median(rates["single"])),
           "async_2_processes_steps_per_s": float(np.median(rates["async_2"])),
           "batched_steps_per_s": {str(B): float(np.median(rates[B])) for B in batches}}
    if pcg is not None:
        out["single_pcg_steps_per_s"] = float(np.median(rates["pcg"]))
        out["direct_over_pcg"] = out["single_steps_per_s"] / out["single_pcg_steps_per_s"]
        pcg.close()
    B0 = batches[-1]
    pump = venvs[B0].unwrapped.pump
    # every array the batched fluid and particles hold (state, histories), per pump
    out["state_bytes_per_pump"] = int(sum(
        a.nbytes for obj in (pump.ns, pump.sim) for a in vars(obj).values()
        if isinstance(a, np.ndarray)) / B0)
    single.close()
    for v in venvs.values():
        v.close()
    return out


def matmul_peak(n: int = 1024, repeats: int = 5) -> float:
    a, b = np.random.default_rng(0).standard_normal((2, n, n))
    a @ b
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        ts.append(time.perf_counter() - t0)
    return 2 * n**3 / float(np.median(ts))


def stream_triad(n: int = 8_000_000, repeats: int = 5) -> float:
    """Memory bandwidth (bytes/s) of a STREAM-style triad a = b + s c on arrays of n float64
    (24 bytes moved per element, as STREAM counts them), the median over repeats."""
    b, c = np.random.default_rng(1).standard_normal((2, n))
    a = np.empty(n)
    ts = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        np.multiply(c, 3.0, out=a)
        np.add(a, b, out=a)
        ts.append(time.perf_counter() - t0)
    # numpy makes two passes (a = s c; a += b): 5 n doubles moved, not STREAM's 3
    return 5 * 8 * n / float(np.median(ts[1:]))


# full passes over a velocity-sized array (3 components x n2 x nz doubles, read + written)
# that one projection step makes, counted from the operators it applies: a tensor-product
# apply (kron3) reads and writes its operand once per direction (3 x 2), the fused convection
# kernel reads u and writes the load and its local derivatives (about 5), and the BDF/EXT
# right-hand side, the projection update and the load about 12 elementwise passes
FIELD_PASSES = {"helmholtz": 2 * 3 * 2, "pressure": 2 * 3 * 2 / 3, "divergence": 3 * 3 * 2 / 3,
                "gradient": 2 * 3 * 3 * 2 / 3, "convection": 5, "elementwise": 12}


def fluid_step_bytes(ops: Operators, B: int) -> float:
    """Bytes one batched projection step of B flows moves to and from memory, estimated from
    the operator sizes (``FIELD_PASSES``; pressure-sized passes counted as velocity-sized)."""
    field = 3 * ops.shape_u[0] * ops.shape_u[1] * 8
    return float(B * field * sum(FIELD_PASSES.values()))


def fluid_step_flops(ops: Operators, B: int) -> float:
    """Floating-point operations of one batched projection step of B flows (the tensor
    contractions of the fast-diagonalised solves, divergence and gradient, and the convection
    kernel), counted from the operator sizes."""
    nx, ny, nz = (o.n_free for o in (*ops.tensor, ops.oz))
    px, py, pz = (o.n_p for o in (*ops.tensor, ops.oz))

    def k3(m, a, b, c, ao, bo, co):  # kron3_apply of (m, a, b, c) to (m, ao, bo, co)
        return 2 * m * (a * b * c * co + a * b * co * bo + a * bo * co * ao)

    helm = 2 * k3(3 * B, nx, ny, nz, nx, ny, nz)
    pres = 2 * k3(B, px, py, pz, px, py, pz)
    div = 3 * k3(B, nx, ny, nz, px, py, pz)
    grad = 2 * 3 * k3(B, px, py, pz, nx, ny, nz)
    m2, mz = ops.mesh.mesh2d, ops.mesh.meshz
    points = m2.E * mz.K * (ops.N + 1) ** 3
    conv = B * points * (3 * 3 * 2 * (ops.N + 1) + 30)
    return float(helm + pres + div + grad + conv)


def quasi_steady_ms(repeats: int) -> dict:
    ops = Operators(box_mesh((24.0, 6.0, 4.0), (12, 3, 2), 4))
    rng = np.random.default_rng(0)
    F = rng.standard_normal((3, *ops.shape_u)) * ops.B
    out = {}
    for method in ("direct", "pcg"):
        s = StokesSolver(ops, 1000.0, 0.0, method=method)
        s.solve(F)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            s.solve(F)
            ts.append(time.perf_counter() - t0)
        out[method] = 1e3 * float(np.median(ts))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32, 64])
    ap.add_argument("--steps", type=int, default=16, help="env steps per repeat (batched)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    res: dict = {"machine": machine(), "preset": "reduced", "control_interval": "T/16",
                 "steps": args.steps, "repeats": args.repeats, "cases": {}}
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):  # one core's peak, whatever the env
        peak = matmul_peak()
    res["matmul_peak_gflops"] = peak / 1e9
    for name in args.cases:
        env_id, kw = CASES[name]
        row = {"env_id": env_id, "kwargs": kw,
               **case_rates(env_id, kw, args.batches, args.steps, args.repeats)}
        if "32" in row["batched_steps_per_s"]:
            row["speedup_32"] = row["batched_steps_per_s"]["32"] / row["single_steps_per_s"]
        res["cases"][name] = row
    qs = quasi_steady_ms(args.repeats)
    res["quasi_steady_step_ms"] = qs
    res["quasi_steady_direct_speedup"] = qs["pcg"] / qs["direct"]
    # the achieved rate of the batched fluid step (box mesh, B = 32)
    from solvers.sem import DEFAULT_THREADS, BatchNavierStokes

    ops = Operators(box_mesh((24.0, 6.0, 4.0), (12, 3, 2), 4))
    B = 32
    ns = BatchNavierStokes(ops, 1.0, 4 / 192, B, threads=DEFAULT_THREADS)
    res["threads"] = DEFAULT_THREADS
    load = np.random.default_rng(0).standard_normal((B, 3, *ops.shape_u)) * ops.B
    state = ns.step(ns.rest(), load)[0]
    ts = []
    for _ in range(args.repeats * 3):
        t0 = time.perf_counter()
        state = ns.step(state, load)[0]
        ts.append(time.perf_counter() - t0)
    t = float(np.median(ts))
    flops = fluid_step_flops(ops, B)
    res["fluid_step_B32_ms"] = 1e3 * t
    res["fluid_step_B32_gflops"] = flops / t / 1e9
    res["fluid_step_fraction_of_peak"] = flops / t / (peak * DEFAULT_THREADS)
    # the roofline: which of the machine's two limits bounds the step
    bw = stream_triad()
    moved = fluid_step_bytes(ops, B)
    res["stream_triad_gbytes_per_s"] = bw / 1e9
    res["fluid_step_B32_gbytes_estimated"] = moved / 1e9
    res["fluid_step_flops_per_pump"] = flops / B
    res["fluid_step_bytes_per_pump"] = moved / B
    res["fluid_step_arithmetic_intensity"] = flops / moved
    res["machine_balance_flops_per_byte"] = peak * DEFAULT_THREADS / bw
    res["fluid_step_roofline_ms"] = 1e3 * max(flops / (peak * DEFAULT_THREADS), moved / bw)
    res["fluid_step_fraction_of_roofline"] = res["fluid_step_roofline_ms"] / res[
        "fluid_step_B32_ms"]
    emit(res, args.out)


if __name__ == "__main__":
    main()
