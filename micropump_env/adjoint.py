"""Gradients of an episode's return through the torch backend with the memory of one control
interval: checkpointing at control intervals.

Reverse mode through a whole episode keeps every step's saved tensors until the backward pass
(about 98 MiB per pump per period on case V). ``episode_return_and_gradient`` instead runs the
episode forward without a graph, keeping the state of the pumps and of the control loop at
the start of each control interval (the pumps' state is a value, kept as it is on the device:
a few hundred kB per pump), then sweeps the
intervals backwards: it restores interval k's state, re-runs that interval with the graph
from leaf copies of the state tensors, and back-propagates the interval's reward plus the
adjoint of its end state (the gradient arriving from the intervals after it), which yields the
gradient in the parameters and the adjoint of the state at the interval's start. Memory: one
interval's graph; cost: one forward without graph more than the plain pass (measured in
docs/gradients.md).

The carried state is the pumps' own value (``BatchPump.state``, an ``FCMBatch``: the fluid's
fields and the particles' state, with the pump's drive state such as a gear's angles: what a
step reads and replaces): at the start of an interval's re-run each of its arrays is replaced
by a leaf copy (``BatchPump.map_state``, a map over the value), so the adjoints flow through
whatever state the next interval reads. Parameters must enter through the actions
(``actions_of(params, k)``): a physical parameter held in the state (trap stiffness,
``differentiate_in``) would be replaced by its snapshot; use the plain pass for those.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np

from solvers.backend import to_numpy

__all__ = ["episode_return_and_gradient"]


def _snapshot(control) -> dict:
    """The start of an interval: the pumps' state, a value (``BatchPump.checkpoint``: the
    arrays themselves, on the device, no copies), and the control loop's."""
    return {"pumps": control.pump.checkpoint(),
            "last_Q": control.last_Q.copy(), "clipped": control.clipped.copy(),
            "rngs": [copy.deepcopy(r.bit_generator.state) for r in control.rngs]}


def _restore(control, snap: dict) -> None:
    control.pump.restore(snap["pumps"])  # the forward pass's values: no graph
    control.last_Q, control.clipped = snap["last_Q"].copy(), snap["clipped"].copy()
    for r, state in zip(control.rngs, snap["rngs"], strict=True):
        r.bit_generator.state = copy.deepcopy(state)


def _make_leaves(control) -> dict:
    """The pumps' state arrays replaced by leaf copies (requiring gradients), returned by
    name (``BatchPump.tensors``)."""
    control.pump.map_state(lambda x: x.detach().requires_grad_(True))
    return control.pump.tensors()


def episode_return_and_gradient(control, actions_of: Callable, params, n_intervals: int,
                                weights: np.ndarray | None = None, checkpoint: bool = True
                                ) -> tuple[float, np.ndarray, dict]:
    """The weighted return sum_k w_k sum_b reward_k[b] of ``n_intervals`` control intervals
    of ``control`` (a ``PumpControl`` on the torch backend, at the episode's start) driven by
    the actions ``actions_of(params, k)`` (a (B, n_actions) tensor, differentiable in the
    tensor ``params``), and its gradient in ``params`` (numpy, params' shape). ``weights``
    (n_intervals,; default 1): e.g. 0 for a start-up transient. ``checkpoint``: the memory
    of one interval (module docstring); False: one graph for the whole episode. Returns
    (return, gradient, record) with ``record["ok"]`` False and ``reason`` where an interval
    terminated (the return NaN, the gradient zero)."""
    import torch

    w = np.ones(n_intervals) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (n_intervals,):
        raise ValueError(f"weights: need one per interval ({n_intervals}), got {w.shape}")
    p0 = params.detach()

    def failed(out):
        if out["terminated"].any():
            b = int(np.nonzero(out["terminated"])[0][0])
            exc = out["failures"][b]
            return float("nan"), np.zeros(tuple(p0.shape)), {
                "ok": False, "reason": f"{type(exc).__name__}: {exc}"}
        return None

    if not checkpoint:
        p = p0.clone().requires_grad_(True)
        total = p.new_zeros(())
        for k in range(n_intervals):
            out = control.step(actions_of(p, k))
            if (bad := failed(out)) is not None:
                return bad
            total = total + float(w[k]) * out["reward"].sum()
        (g,) = torch.autograd.grad(total, [p])
        return float(total.detach()), to_numpy(g).copy(), {"ok": True, "reason": ""}
    snaps, total = [], 0.0
    with torch.no_grad():
        for k in range(n_intervals):
            snaps.append(_snapshot(control))
            out = control.step(actions_of(p0, k))
            if (bad := failed(out)) is not None:
                return bad
            total += float(w[k]) * float(out["reward"].sum())
    end = _snapshot(control)
    grad = torch.zeros_like(p0)
    adjoint: dict = {}
    for k in reversed(range(n_intervals)):
        _restore(control, snaps[k])
        leaves = _make_leaves(control)
        p = p0.clone().requires_grad_(True)
        out = control.step(actions_of(p, k))
        L = float(w[k]) * out["reward"].sum()
        state = control.pump.tensors()
        for key, lam in adjoint.items():  # the gradient arriving from the later intervals
            L = L + (lam * state[key]).sum()
        inputs = [p, *leaves.values()]
        grads = torch.autograd.grad(L, inputs, allow_unused=True)
        if grads[0] is not None:
            grad = grad + grads[0]
        adjoint = {key: g for key, g in zip(leaves, grads[1:], strict=True) if g is not None}
    _restore(control, end)  # where the forward pass ended
    return total, to_numpy(grad).copy(), {"ok": True, "reason": ""}
