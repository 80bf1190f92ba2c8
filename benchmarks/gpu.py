"""Aggregate env steps per second of the batched vector env on the numpy backend and on torch
(CPU, and CUDA when torch sees a device), for B = 1, 64, 512, 4096 pumps (as memory and
``--max-seconds`` allow), with the floating-point rate the step achieves against the
device's measured matrix-multiply peak (float64). Case V (quasi-steady Stokes, direct solve):
the configuration the torch backend steps; case II and the gear are reported as not on
torch yet. Medians over repeats; set-up and the first (warm-up) step excluded.

    python benchmarks/gpu.py [--batches 1 64 512 4096] [--steps 4] [--repeats 3]
                             [--backends numpy torch-cpu torch-cuda] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401
from solvers.sem.operators import Operators

CASE = ("PeristalticPump-v0", {"case": "V"})
NOT_ON_TORCH = {"II": "the projection scheme (unsteady, with convection) is numpy only",
                "gear": "the lobed channel's curved walls are numpy only"}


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


def matmul_peak(backend: str, n: int = 2048, repeats: int = 5) -> float:
    """float64 matrix-multiply rate (flop/s) of the backend's device, median over repeats."""
    if backend == "numpy":
        a, b = np.random.default_rng(0).standard_normal((2, n, n))
        mm, sync = (lambda: a @ b), (lambda: None)
    else:
        import torch

        dev = "cuda" if backend == "torch-cuda" else "cpu"
        a, b = torch.randn(2, n, n, dtype=torch.float64, device=dev)
        mm = lambda: a @ b  # noqa: E731
        sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    mm()
    sync()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        mm()
        sync()
        ts.append(time.perf_counter() - t0)
    return 2 * n**3 / float(np.median(ts))


def rate(backend: str, B: int, steps: int, repeats: int) -> dict:
    """Aggregate env steps/s of ``gym.make_vec(case V, num_envs=B)`` on ``backend``."""
    kw = dict(CASE[1])
    sync = lambda: None  # noqa: E731
    if backend != "numpy":
        kw.update(backend="torch", device="cuda" if backend == "torch-cuda" else "cpu")
        if backend == "torch-cuda":
            import torch

            sync = torch.cuda.synchronize
    env = gym.make_vec(CASE[0], num_envs=B, max_episode_steps=None, **kw)
    env.reset(seed=0)
    env.action_space.seed(0)
    env.step(env.action_space.sample())  # warm-up
    sync()
    ts = []
    for _ in range(repeats):
        acts = [env.action_space.sample() for _ in range(steps)]
        t0 = time.perf_counter()
        for a in acts:
            env.step(a)
        sync()
        ts.append(time.perf_counter() - t0)
    base = env.unwrapped
    n_sub, ops, n = base.control.n_sub, base.pump.ops, base.pump.sim.n
    env.close()
    dt = float(np.median(ts))
    flops = quasi_steady_flops(ops, B, n) * n_sub * steps
    return {"env_steps_per_s": B * steps / dt, "fluid_steps_per_env_step": n_sub,
            "gflops": flops / dt / 1e9}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 512, 4096])
    ap.add_argument("--steps", type=int, default=4, help="env steps timed per repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--backends", nargs="+", default=["numpy", "torch-cpu", "torch-cuda"])
    ap.add_argument("--max-seconds", type=float, default=120.0,
                    help="skip larger batches of a backend once one repeat set took longer")
    ap.add_argument("--out", help="also write the JSON here")
    a = ap.parse_args()
    try:
        import torch

        have_cuda = torch.cuda.is_available()
        devices = {"torch": torch.__version__,
                   "cuda": torch.cuda.get_device_name(0) if have_cuda else None}
    except ImportError:
        have_cuda, devices = False, {"torch": None, "cuda": None}
    result = {"machine": {**machine(), **devices}, "case": "V (quasi-steady, direct solve)",
              "steps": a.steps, "repeats": a.repeats, "not_on_torch": NOT_ON_TORCH,
              "backends": {}}
    for backend in a.backends:
        if backend == "torch-cuda" and not have_cuda:
            result["backends"][backend] = {"skipped": "no CUDA device"}
            continue
        if backend != "numpy" and devices["torch"] is None:
            result["backends"][backend] = {"skipped": "torch is not installed"}
            continue
        peak = matmul_peak(backend)
        rows = {}
        for B in a.batches:
            t0 = time.perf_counter()
            try:
                rows[str(B)] = rate(backend, B, a.steps, a.repeats)
            except (MemoryError, RuntimeError) as exc:  # CUDA out of memory, or a budget
                rows[str(B)] = {"skipped": f"{type(exc).__name__}: {str(exc)[:200]}"}
                break
            rows[str(B)]["fraction_of_peak"] = rows[str(B)]["gflops"] * 1e9 / peak
            if time.perf_counter() - t0 > a.max_seconds:
                break
        result["backends"][backend] = {"matmul_peak_gflops": peak / 1e9, "batches": rows}
    emit(result, a.out)


if __name__ == "__main__":
    main()
