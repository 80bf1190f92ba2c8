"""The torch step brings values to the host at most once per fluid step (the checks that
decide sub-steps and failures, in one transfer), and never in the pumps or the control loop
between fluid steps: what a captured device step (CUDA graphs, ``torch.compile``) needs.
Counted on CPU by a TorchFunctionMode that sees every tensor method that copies device
values to the host (``item``, ``bool``, ``float``, ``numpy``, ``tolist``, ``nonzero``, ...)."""

import collections
import traceback

import gymnasium as gym
import numpy as np
import pytest

import micropump_env  # noqa: F401
from micropump_env.pumps import PeristalticConfig
from micropump_env.pumps.gear import BatchGearPump
from micropump_env.pumps.peristaltic import BatchPeristalticPump

torch = pytest.importorskip("torch")
TorchFunctionMode = pytest.importorskip("torch.overrides").TorchFunctionMode

# tensor methods whose result needs the device's values on the host
HOST = frozenset({"item", "__bool__", "__float__", "__int__", "__index__", "numpy",
                  "__array__", "tolist", "nonzero", "unique", "masked_select"})
STEPS = 6


class HostCopies(TorchFunctionMode):
    """Counts the host synchronisations inside the ``with`` block, by the line that asked."""

    def __init__(self) -> None:
        super().__init__()
        self.where = collections.Counter()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        if name in HOST:
            frame = traceback.extract_stack(limit=3)[0]
            self.where[f"{name} at {frame.filename.rsplit('/', 2)[-1]}:{frame.lineno}"] += 1
        return func(*args, **(kwargs or {}))

    @property
    def count(self) -> int:
        return sum(self.where.values())


def _pump(kind: str):
    if kind == "gear":
        return BatchGearPump(2, backend="torch")
    return BatchPeristalticPump(2, PeristalticConfig(case=kind), backend="torch")


@pytest.mark.parametrize("kind", ["II", "V", "gear"])
def test_a_torch_pump_step_syncs_the_host_once(kind):
    pump = _pump(kind)
    pump.advance(2)  # the first step after a reset computes its CFL speeds itself
    with HostCopies() as h:
        _, _, failed_at, _ = pump.advance(STEPS)
    assert (failed_at < 0).all()
    assert h.count <= STEPS, dict(h.where)
    # the mode sees what it should: a tensor's bool is a host copy
    with HostCopies() as h:
        bool(torch.ones(1) > 0)
    assert h.count == 1


@pytest.mark.parametrize("env_id, kw", [("PeristalticPump-v1", {"case": "II"}),
                                        ("PeristalticPump-v1", {"case": "V"}),
                                        ("GearPump-v1", {})])
def test_the_control_loop_adds_no_sync_between_fluid_steps(env_id, kw):
    """A control interval of the torch control loop (``control.step``, differentiable) costs
    at most one host copy per fluid step plus the interval's own results."""
    env = gym.make(env_id, backend="torch", **kw).unwrapped
    env.reset(seed=0)
    control = env.control
    n = control.n_sub
    act = torch.zeros(1, env.action_space.shape[0], dtype=torch.float64, requires_grad=True)
    control.step(act)
    with HostCopies() as h:
        out = control.step(act)
    assert not out["terminated"].any()
    # n fluid steps, and the interval's end: the mean flux kept for the next observation
    # and the Q table of the info (two copies)
    assert h.count <= n + 2, dict(h.where)
    out["reward"].sum().backward()
    assert np.isfinite(act.grad.numpy()).all()
