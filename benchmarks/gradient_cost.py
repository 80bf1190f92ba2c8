"""The cost of an exact gradient of an episode's return on the torch backend: wall time of a
numpy forward, a torch forward, a gradient holding the whole graph and a gradient checkpointed
at control intervals (``micropump_env.adjoint``), and the memory of the saved tensors (the
bytes of the distinct storages that autograd keeps for the backward pass: the whole episode's,
or the largest one interval's when checkpointed). One pump, ``--periods`` drive periods of
control intervals with random actions; medians over repeats.

    python benchmarks/gradient_cost.py [--cases II V gear] [--periods 1] [--repeats 3]
                                       [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401
from micropump_env.adjoint import episode_return_and_gradient

CASES = {"II": ("PeristalticPump-v1", {"case": "II"}), "V": ("PeristalticPump-v1", {"case": "V"}),
         "gear": ("GearPump-v1", {})}


class SavedBytes:
    """The bytes of the distinct storages autograd saves while active (``saved_tensors_hooks``):
    ``peak`` the largest total between ``mark()`` calls, ``total`` since the start."""

    def __init__(self) -> None:
        self.seen: set = set()
        self.now = self.total = self.peak = 0

    def pack(self, t):
        key = (t.untyped_storage().data_ptr(), t.device)
        if key not in self.seen:
            self.seen.add(key)
            n = t.untyped_storage().nbytes()
            self.now += n
            self.total += n
            self.peak = max(self.peak, self.now)
        return t

    def mark(self) -> None:
        self.seen.clear()
        self.now = 0


def measure(env_id: str, kwargs: dict, periods: int, repeats: int) -> dict:
    import torch

    envs = {bk: gym.make(env_id, backend=bk, **kwargs).unwrapped for bk in ("numpy", "torch")}
    ct = envs["torch"].control
    n_int = int(round(periods * ct.period / ct.control_interval))
    A = np.random.default_rng(0).uniform(-0.8, 0.8, (n_int, envs["numpy"].action_space.shape[0]))
    At = torch.tensor(A)

    def actions(p, k):
        return p[k][None]

    def forward(bk):
        env = envs[bk]
        env.reset(seed=0)
        for k in range(n_int):
            env.control.step(A[k][None] if bk == "numpy" else At[k][None])

    times = {"numpy_forward": [], "torch_forward": [], "gradient_full_graph": [],
             "gradient_checkpointed": []}
    for _ in range(repeats):
        for name, fn in (("numpy_forward", lambda: forward("numpy")),
                         ("torch_forward", lambda: forward("torch"))):
            t0 = time.perf_counter()
            if name == "torch_forward":
                with torch.no_grad():
                    fn()
            else:
                fn()
            times[name].append(time.perf_counter() - t0)
        for ck, name in ((False, "gradient_full_graph"), (True, "gradient_checkpointed")):
            envs["torch"].reset(seed=0)
            t0 = time.perf_counter()
            episode_return_and_gradient(ct, actions, At, n_int, checkpoint=ck)
            times[name].append(time.perf_counter() - t0)
    # memory: the saved tensors of the whole graph, and of each interval's graph alone
    full, per = SavedBytes(), SavedBytes()
    envs["torch"].reset(seed=0)
    p = At.clone().requires_grad_(True)
    with torch.autograd.graph.saved_tensors_hooks(full.pack, lambda t: t):
        for k in range(n_int):
            ct.step(actions(p, k))
    envs["torch"].reset(seed=0)
    with torch.autograd.graph.saved_tensors_hooks(per.pack, lambda t: t):
        for k in range(n_int):
            per.mark()
            ct.step(actions(At.clone().requires_grad_(True), k))
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"env": env_id, "kwargs": kwargs, "intervals": n_int, "periods": periods,
            "seconds": med,
            "gradient_full_over_torch_forward": med["gradient_full_graph"] / med["torch_forward"],
            "gradient_checkpointed_over_torch_forward":
                med["gradient_checkpointed"] / med["torch_forward"],
            "gradient_checkpointed_over_numpy_forward":
                med["gradient_checkpointed"] / med["numpy_forward"],
            "saved_MiB_full_graph_per_period": full.total / 2**20 / periods,
            "saved_MiB_checkpointed_peak": per.peak / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--periods", type=int, default=1, help="drive periods of the episode")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    runs = [measure(*CASES[c], args.periods, args.repeats) | {"case": c} for c in args.cases]
    emit({"machine": {**machine(), "torch": torch.__version__, "torch_threads": 1},
          "runs": runs}, args.out)


if __name__ == "__main__":
    main()
