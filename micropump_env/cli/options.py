"""The options several commands share (preset, evaluator, thermal noise, the simulator's
array backend) and the checks of the backend they name, before any work."""

from __future__ import annotations

import argparse

from ..registration import BASE_ID
from .contract import LazyChoices

__all__ = ["ARRAY_BACKENDS", "AUTO_SPACES", "BACKEND_DEFAULTS", "CHECKPOINT_HELP", "DTYPES",
           "EVALUATORS", "RESTART_MODES", "RL_LIBRARIES", "SPACES", "VEC_ENVS",
           "add_backend_args", "add_env_args", "add_evaluator_args", "add_json", "add_preset",
           "add_thermal_args", "backend_context", "backend_env_kwargs", "check_backend",
           "chose_torch", "emit", "evaluator", "given_backend", "json_object", "start_drive",
           "thermal_overrides", "torch_backend"]

# the library's choices, read from it when a value is checked or --help printed
RESTART_MODES = LazyChoices("agents.cmaes", "RESTART_MODES")
SPACES = LazyChoices("agents.waveforms", "SPACES")
AUTO_SPACES = LazyChoices("agents.waveforms", "SPACES", before=("auto",))
VEC_ENVS = LazyChoices("agents.rl", "VEC_ENVS")
EVALUATORS = LazyChoices("agents.evaluators", "EVALUATORS")
ARRAY_BACKENDS = LazyChoices("solvers.backend", "BACKENDS")
DTYPES = LazyChoices("solvers.backend", "DTYPES")
RL_LIBRARIES = ("sb3", "rllib")  # the RL libraries of `micropump train --library`

# the simulator's array backend (--backend, --device, --dtype) when none is given
BACKEND_DEFAULTS = {"backend": "numpy", "device": "cpu", "dtype": "float64"}

CHECKPOINT_HELP = ("checkpoint the gradient at control intervals: the memory of one interval's "
                   "graph instead of the episode's, for one more forward pass "
                   "(micropump_env.adjoint)")


def json_object(text: str) -> dict:
    """``--env-kwargs``' value: a JSON object, with no NaN or infinity (argparse reports the
    ValueError as one line and exit 2)."""
    import json

    def no_constant(name: str):
        raise ValueError(f"{name} is not a JSON number")

    value = json.loads(text, parse_constant=no_constant)
    if not isinstance(value, dict):
        raise ValueError("not a JSON object")
    return value


json_object.__name__ = "JSON object"  # argparse names the type in its message


def add_env_args(p: argparse.ArgumentParser, example: str) -> None:
    """``--env`` (an environment id) and ``--env-kwargs`` (its arguments, a JSON object)."""
    p.add_argument("--env", default=BASE_ID, help=f"environment id (default {BASE_ID})")
    p.add_argument("--env-kwargs", type=json_object, default={}, metavar="JSON",
                   help=f"environment arguments, e.g. '{example}'")


def emit(out: dict, as_json: bool) -> None:
    """Print a result as strict JSON or as 'key: value' lines."""
    from .contract import print_json

    if as_json:
        print_json(out)
    else:
        print("\n".join(f"{k}: {v}" for k, v in out.items()))


def thermal_overrides(args: argparse.Namespace) -> dict:
    return {k: v for k, v in (("kT", args.kT), ("peclet", args.peclet)) if v is not None}


def check_backend(kw: dict) -> None:
    """The backend that ``kw`` names (``backend``, ``device``, ``dtype``), checked before any
    work by ``solvers.backend.get_backend``: torch installed, a device it reaches, float32 on
    torch only (a ValueError naming the parameter; a missing torch too)."""
    if not any(name in kw for name in BACKEND_DEFAULTS):
        return
    from solvers.backend import get_backend

    try:
        get_backend(kw.get("backend", "numpy"), kw.get("device"), kw.get("dtype", "float64"))
    except ImportError as exc:  # torch is optional: one line naming backend=, not a traceback
        raise ValueError(str(exc)) from None


def given_backend(backend, device, dtype) -> str:
    """The backend flags given, as typed (``--backend torch --dtype float32``)."""
    return " ".join(f"--{n} {v}" for n, v in
                    (("backend", backend), ("device", device), ("dtype", dtype)) if v is not None)


def backend_env_kwargs(env_id: str, env_kwargs, backend: str | None, device: str | None,
                        dtype: str | None):
    """``env_kwargs`` (a copy) with the simulator's backend of ``--backend``, ``--device`` and
    ``--dtype`` (None: not given) in it. A name given both as a flag and in ``env_kwargs``
    must have one value (``agents.evaluators.one_value``); a flag at its default (numpy, cpu,
    float64) adds nothing, so a numpy run gets the arguments it got without the flags. The
    backend is checked before any work (``check_backend``), and so is that ``env_id`` takes
    the arguments given as flags (``agents.evaluators.env_parameters``)."""
    if not isinstance(env_kwargs, dict):  # the command's own check names --env-kwargs
        return env_kwargs
    from agents.evaluators import check_env_id, env_parameters, one_value

    kw = dict(env_kwargs)
    flags = {"backend": backend, "device": device, "dtype": dtype}
    for name, value in flags.items():
        if value is None:
            continue
        one_value(kw, name, value, None, name)
        if value == BACKEND_DEFAULTS[name]:
            kw.pop(name, None)
        else:
            kw[name] = value
    given = [n for n, v in flags.items() if n in kw and v is not None]
    if given:
        check_env_id(env_id)
        if any(n not in env_parameters(env_id) for n in given):
            raise ValueError(f"{given_backend(backend, device, dtype)}: {env_id} takes no "
                             "backend, device or dtype argument (it runs on numpy only)")
    check_backend(kw)
    return kw


def torch_backend(args: argparse.Namespace, what: str) -> tuple[dict, str, str]:
    """For a command that differentiates through the simulator (torch its only backend):
    ``--env-kwargs`` without ``backend``, ``device`` and ``dtype``, and the device and dtype
    of ``--device``/``--dtype`` or of ``--env-kwargs`` (one value each; default cpu,
    float64), checked before any work."""
    from agents.evaluators import one_value

    kw = dict(args.env_kwargs) if isinstance(args.env_kwargs, dict) else args.env_kwargs
    if not isinstance(kw, dict):
        return kw, args.device or "cpu", args.dtype or "float64"
    backend = one_value(kw, "backend", args.backend, "torch", "backend")
    device = one_value(kw, "device", args.device, "cpu", "device")
    dtype = one_value(kw, "dtype", args.dtype, "float64", "dtype")
    for name in BACKEND_DEFAULTS:
        kw.pop(name, None)
    if backend != "torch":
        raise ValueError(f"--backend {backend}: {what} takes the exact gradient through the "
                         "simulator, which needs --backend torch")
    check_backend({"backend": "torch", "device": device, "dtype": dtype})
    return kw, device, dtype


def chose_torch(args: argparse.Namespace) -> bool:
    """Whether the command line asked for the torch backend with ``--backend torch``."""
    b = getattr(args, "backend", None)
    return b == "torch" or (isinstance(b, list) and "torch" in b)


def backend_context(args: argparse.Namespace, msg: str) -> str:
    """A library refusal of what the torch backend does not step (``scheme='projection': the
    torch backend steps ...``), prefixed with the flag that chose it."""
    if chose_torch(args) and "torch backend" in msg and "--backend" not in msg:
        return f"--backend torch: {msg}"
    return msg


def evaluator(args: argparse.Namespace):
    from agents.evaluators import make_evaluator

    if args.workers < 1:
        raise ValueError(f"--workers {args.workers}: must be a positive number of workers")
    return make_evaluator(args.evaluator, args.workers, args.scheduler)


def start_drive(path: str | None):
    if path is None:
        return None
    from agents.cmaes import load_reported_drive

    return load_reported_drive(path, option="start")


def add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print a JSON object")


def add_preset(p: argparse.ArgumentParser, default: str | None = "reduced") -> None:
    """``--preset``; ``default`` None where ``--env-kwargs`` may give it too (the command
    takes it from there, refuses two different values, and defaults to reduced)."""
    p.add_argument("--preset", default=default, choices=["reduced", "paper"],
                   help="resolution: reduced (default, for learning) or paper (reproduction)")


def add_evaluator_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--evaluator", default="serial", choices=EVALUATORS,
                   help="where evaluations run: serial (default), pool (local processes), "
                        "dask, or batched (a population stepped in lockstep in this process)")
    p.add_argument("--workers", type=int, default=2, help="pool / LocalCluster workers")
    p.add_argument("--scheduler", help="address of a running Dask scheduler (dask evaluator)")


def add_backend_args(p: argparse.ArgumentParser, gradient: bool = False,
                      backend: bool = True) -> None:
    """``--backend``, ``--device`` and ``--dtype``: where the simulator's numbers live
    (``solvers.backend``), None when not given (a numpy run gets no extra argument).
    ``gradient``: the command takes gradients through the simulator (torch its only backend);
    ``backend`` False: the command names ``--backend`` itself (train)."""
    if gradient:
        p.add_argument("--backend", choices=ARRAY_BACKENDS,
                       help="array backend of the simulator: torch (default and needed: the "
                            "gradient is taken by reverse mode through it)")
    elif backend:
        p.add_argument("--backend", choices=ARRAY_BACKENDS,
                       help="array backend of the simulator: numpy (default; numba kernels) "
                            "or torch (differentiable, the numpy numbers to round-off, on a "
                            "CPU or CUDA device; what it does not step yet is refused with "
                            "the reason: docs/gradients.md)")
    torch_note = "" if gradient else " (with --backend torch)"
    p.add_argument("--device", metavar="DEVICE",
                   help=f"torch device of the simulator: cpu (default), cuda, cuda:1, ..."
                        f"{torch_note}")
    p.add_argument("--dtype", choices=DTYPES,
                   help=f"floating point of the simulator: float64 (default) or float32"
                        f"{torch_note}")


def add_thermal_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--kT", type=float, help="thermal energy per unit density, um^5/s^2 "
                   "(default 0: no Brownian motion)")
    g.add_argument("--peclet", type=float, help="Peclet number drive force x a / kT instead "
                   "of --kT (see `micropump thermal units`)")
    p.add_argument("--seed", type=int, default=0, help="seed of the thermal noise (default 0)")
