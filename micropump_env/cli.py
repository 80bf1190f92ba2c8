"""The ``micropump`` console script: parses, calls the library, prints. Every command has
``--help``. Imported by nothing; the agents are imported only inside the commands that use
them."""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys

__all__ = ["ARRAY_BACKENDS", "DTYPES", "EVALUATORS", "INTERRUPT_GRACE_SECONDS", "PARAMETER_FLAGS",
           "RESTART_MODES", "RL_BACKENDS", "SPACES", "STOP_SIGNALS", "VEC_ENVS", "build_parser",
           "flag_message", "main"]

# choices of the agents' options, named here so that the parser (and --help) needs no agent
# import; tests/test_cli.py checks them against agents.cmaes, agents.waveforms, agents.evaluators
RESTART_MODES = ("ipop", "bipop")
SPACES = ("fourier", "wave")
VEC_ENVS = ("batched", "subproc", "dummy")
EVALUATORS = ("serial", "pool", "dask", "batched")
# the simulator's array backends and floating-point types (solvers.backend.BACKENDS, DTYPES;
# tests/test_cli_backend.py checks them) and the RL libraries of `micropump train --backend`
ARRAY_BACKENDS = ("numpy", "torch")
DTYPES = ("float64", "float32")
RL_BACKENDS = ("sb3", "rllib")

# The one place where the library's parameter names become this script's flags. The library's
# messages name parameters (``steps=0: must be ...``, advice such as ``give a larger steps=``);
# ``flag_message`` rewrites them into the flags a command-line user typed (``--steps 0: ...``,
# ``give a larger --steps``) before main prints them.
PARAMETER_FLAGS = {
    "K": "--K",
    "address": "--address",
    "backend": "--backend",
    "budget": "--budget",
    "case": "--case",
    "device": "--device",
    "drive": "--drive",
    "dtype": "--dtype",
    "env_kwargs": "--env-kwargs",
    "episodes": "--episodes",
    "hyperparams": "--hyperparams",
    "initial": "--initial",
    "intervals": "--intervals",
    "n_envs": "--n-envs",
    "num_env_runners": "--env-runners",
    "out": "--out",
    "page": "--page",
    "peclets": "--peclet",
    "periods": "--periods",
    "plot": "--plot",
    "popsize": "--popsize",
    "power_budget": "--power-budget",
    "preset": "--preset",
    "residual": "--residual",
    "restarts": "--restarts",
    "resume": "--resume",
    "seed": "--seed",
    "seeds": "--seeds",
    "sigma0": "--sigma0",
    "start": "--x0",
    "steps": "--steps",
    "t_max": "--t-max",
    "vec_env": "--vec-env",
}
_NAMES = "|".join(sorted(map(re.escape, PARAMETER_FLAGS), key=len, reverse=True))
_LEADING_NAME = re.compile(rf"^({_NAMES}):(?=\s)")  # "seeds: at least one ..."
_NAME_IS = re.compile(rf"(?<!\S)({_NAMES})=(.?)")  # "steps=0: ...", "... with resume=, or"


CHECKPOINT_HELP = ("checkpoint the gradient at control intervals: the memory of one interval's "
                   "graph instead of the episode's, for one more forward pass "
                   "(micropump_env.adjoint)")

def flag_message(msg: str) -> str:
    """A library message with its parameter mentions as this script's flags
    (``PARAMETER_FLAGS``): ``name=value`` becomes ``--flag value``, a bare ``name=`` (advice:
    ``continue it with resume=``) ``--flag``, and a leading ``name:`` ``--flag:``. Only names at
    the start of the message or after white space are read as mentions."""
    def one(m: re.Match) -> str:
        after = m.group(2)
        gap = " " if after and not after.isspace() and after not in ",;:.)" else ""
        return PARAMETER_FLAGS[m.group(1)] + gap + after

    msg = _LEADING_NAME.sub(lambda m: PARAMETER_FLAGS[m.group(1)] + ":", msg)
    return _NAME_IS.sub(one, msg)


def _emit(out: dict, as_json: bool) -> None:
    """Print a result as JSON or as 'key: value' lines."""
    if as_json:
        _print_json(out, default=float)
    else:
        print("\n".join(f"{k}: {v}" for k, v in out.items()))


_json_stdout = None  # main's stdout while a --json command runs with its other output on stderr


def _print_json(obj, indent: int = 2, **kw) -> None:
    """Print a command's JSON result: to the real stdout (main sends the rest of a --json
    command's printing, e.g. stable-baselines3's evaluation lines, to stderr)."""
    print(json.dumps(obj, indent=indent, **kw), file=_json_stdout or sys.stdout, flush=True)


# -- commands ---------------------------------------------------------------------------------
def _cmd_validate_poiseuille(args: argparse.Namespace) -> int:
    from solvers.validation import poiseuille_report

    out = poiseuille_report(march=args.march, N_slit=args.N_slit, N=args.N,
                            elements=tuple(args.elements), ratio=args.ratio)
    if args.json:
        _print_json(out, default=float)
        return 0
    for case in (out["slit"], out["duct"]):
        print(f"{case['case']:5s} N={case['N']} elements={case['elements']:3d} "
              f"unknowns/component={case['unknowns_per_component']:6d}  "
              f"max rel error {case['max_rel_error']:.3e}  "
              f"divergence {case['divergence_rel']:.1e}  ({case['seconds']:.2f} s)")
    return 0


def _cmd_validate_table1(args: argparse.Namespace) -> int:
    from micropump_env.studies import run_table1

    out = run_table1(args.resolution, dipole=args.dipole, t_max=args.t_max,
                     progress=not args.json and sys.stderr.isatty())
    out.pop("history")
    if not out["steady_state"]:
        change = out["restoring_force_last_rel_change"]
        print(f"micropump: warning: the held particles did not reach steady state by t = "
              f"{out['t_end']:g} (largest relative change of drag and torque over the last "
              f"time unit: {'unknown' if change is None else f'{change:.2e}'}, tolerance "
              f"{out['rtol_steady']:g}): the forces below are not converged; raise --t-max",
              file=sys.stderr)
    if args.json:
        _print_json(out)
        return 0
    print(f"Table 1 at resolution {out['resolution']} (N={out['N']}, "
          f"{out['velocity_unknowns']} unknowns/component, {out['wall_s']:.1f} s):")
    for name in ("particle_1", "particle_2"):
        p, s = out[name], out[name]["paper_fcm"]
        print(f"  {name}: drag {p['drag']:.3f} (paper {s['drag']}, {p['drag_rel_diff']:+.2%})"
              f"  lift {p['lift']:.3f} (paper {s['lift']})  torque x3 {p['torque']:.3f} "
              f"(paper {s['torque']}, {p['torque_rel_diff']:+.2%})")
    return 0


def _cmd_validate_thermal(args: argparse.Namespace) -> int:
    from solvers.thermal import thermal_report

    out = thermal_report(quick=args.quick, seed=args.seed)
    if args.json:
        _print_json(out, default=float)
        return 0
    m, d, w = out["mobility_covariance"], out["periodic_diffusion"], out["wall_uniformity"]
    print(f"mobility covariance (duct): rel error {m['rel_error']:.3f} (sampling error "
          f"{m['sampling_error']:.3f}, {m['samples']} samples)")
    print(f"diffusion (periodic box): D = {d['D']:.4g} against kT M = {d['D_ref']:.4g}, "
          f"z = {d['z']:+.2f} standard errors ({d['steps']} steps)")
    print(f"wall-normal density (slit): chi-squared p = {w['p']:.3g} with the drift, "
          f"{out['wall_uniformity_p_without_drift']:.3g} without ({w['samples']} samples)")
    return 0


def _thermal_overrides(args: argparse.Namespace) -> dict:
    return {k: v for k, v in (("kT", args.kT), ("peclet", args.peclet)) if v is not None}


def _cmd_thermal_units(args: argparse.Namespace) -> int:
    from micropump_env.pumps import thermal_parameters

    out = thermal_parameters(args.temperature, args.viscosity, args.density,
                             case=args.case, preset=args.preset)
    _emit(out, args.json)
    return 0


def _cmd_thermal_flux(args: argparse.Namespace) -> int:
    from agents.evaluators import check_seed
    from agents.thermal_study import flux_vs_peclet, plot_flux_vs_peclet
    from solvers.io import check_output_file, write_atomic

    drives: dict = {"wave": None}
    for item in args.drive or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not os.path.isfile(path):
            raise ValueError(f"--drive {item!r}: must be NAME=PATH of an existing best.json")
        drives[name] = path
    check_seed(args.seed)
    if args.seeds < 1:
        raise ValueError(f"--seeds {args.seeds}: must be a positive number of episodes")
    for path, option in ((args.out, "out"), (args.plot, "plot")):
        if path is not None:  # refused before the work, not after it
            check_output_file(path, option)
    backend = _backend_env_kwargs("PeristalticPump-v0", {}, args.backend, args.device,
                                  args.dtype)
    seeds = list(range(args.seed, args.seed + args.seeds))
    res = flux_vs_peclet(args.case, args.peclet, seeds, drives, periods=args.periods,
                         preset=args.preset, steps_per_period=args.steps_per_period,
                         env_kwargs=backend, progress=not args.json and sys.stderr.isatty())
    res["command"] = " ".join(
        ["micropump thermal flux --case", args.case, "--peclet",
         *(f"{v:g}" for v in args.peclet), "--seeds", str(args.seeds), "--seed",
         str(args.seed), "--periods", str(args.periods), "--preset", args.preset,
         *(["--steps-per-period", str(args.steps_per_period)] if args.steps_per_period else []),
         *(f"--drive {d}" for d in args.drive or []),
         *([_given_backend(*(backend.get(n) for n in BACKEND_DEFAULTS))] if backend else [])])
    if args.out:
        write_atomic(args.out, json.dumps(res, indent=1, allow_nan=False) + "\n")
    if args.plot:
        plot_flux_vs_peclet(res, args.plot, res["command"])
    if args.json:
        _print_json(res, indent=1, allow_nan=False)
    else:
        for r in res["rows"]:
            pe = _pe_label(r["peclet"])
            val = ("all failed" if r["mean"] is None else f"{r['mean']:.4f}" if r["ci"] is None
                   else f"{r['mean']:.4f} +- {r['ci']:.4f}")
            print(f"Pe {pe:>5s}  {r['drive']:>10s}: Q/(a^3 omega) {val}  (n={r['n']}, failed "
                  f"{r['failed']})")
    failed = [r for r in res["rows"] if r["failed"]]
    if failed:  # a mean over the survivors is not the study that was asked for
        what = "; ".join(
            f"Pe {_pe_label(r['peclet'])} {r['drive']}: {r['failed']} of "
            f"{r['failed'] + r['n']} episodes failed ({', '.join(r['reasons']) or 'no reason'})"
            for r in failed)
        print(_one_line(f"micropump: error: {what}; the means above leave them out (more "
                        "--steps-per-period, e.g. 384, keeps noisy runs stable)"),
              file=sys.stderr)
        return 2
    return 0


def _pe_label(peclet: float | None) -> str:
    return "inf" if peclet is None else f"{peclet:g}"


# -- the simulator's array backend (--backend, --device, --dtype) -----------------------------
BACKEND_DEFAULTS = {"backend": "numpy", "device": "cpu", "dtype": "float64"}


def _check_backend(kw: dict) -> None:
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


def _given_backend(backend, device, dtype) -> str:
    """The backend flags given, as typed (``--backend torch --dtype float32``)."""
    return " ".join(f"{PARAMETER_FLAGS[n]} {v}" for n, v in
                    (("backend", backend), ("device", device), ("dtype", dtype)) if v is not None)


def _backend_env_kwargs(env_id: str, env_kwargs, backend: str | None, device: str | None,
                        dtype: str | None):
    """``env_kwargs`` (a copy) with the simulator's backend of ``--backend``, ``--device`` and
    ``--dtype`` (None: not given) in it. A name given both as a flag and in ``env_kwargs``
    must have one value (``agents.evaluators.one_value``); a flag at its default (numpy, cpu,
    float64) adds nothing, so a numpy run gets the arguments it got without the flags. The
    backend is checked before any work (``_check_backend``), and so is that ``env_id`` takes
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
            raise ValueError(f"{_given_backend(backend, device, dtype)}: {env_id} takes no "
                             "backend, device or dtype argument (it runs on numpy only)")
    _check_backend(kw)
    return kw


def _torch_backend(args: argparse.Namespace, what: str) -> tuple[dict, str, str]:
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
    _check_backend({"backend": "torch", "device": device, "dtype": dtype})
    return kw, device, dtype


def _chose_torch(args: argparse.Namespace) -> bool:
    """Whether the command line asked for the torch backend with ``--backend torch``."""
    b = getattr(args, "backend", None)
    return b == "torch" or (isinstance(b, list) and "torch" in b)


def _backend_context(args: argparse.Namespace, msg: str) -> str:
    """A library refusal of what the torch backend does not step (``scheme='projection': the
    torch backend steps ...``), prefixed with the flag that chose it."""
    if _chose_torch(args) and "torch backend" in msg and "--backend" not in msg:
        return f"--backend torch: {msg}"
    return msg


def _cmd_mesh_lobed(args: argparse.Namespace) -> int:
    from solvers.plot import plot_mesh2d
    from solvers.sem import lobed_mesh

    cav = [tuple(c) for c in args.cavity] if args.cavity else [(args.L1 / 2, 2.25, 3.5),
                                                               (args.L1 / 2, -2.25, 3.5)]
    m = lobed_mesh(L1=args.L1, W2=args.W2, W3=args.W3, cavities=cav, N=args.N)
    exact_volume = m.info["exact_area"] * args.W3
    info = {"elements": m.n_elements, "elements_x1x2": m.mesh2d.E, "N": m.N,
            "velocity_unknowns_per_component": m.n_velocity, "pressure_unknowns": m.n_pressure,
            "volume": m.volume, "exact_volume": exact_volume,
            "volume_rel_error": abs(m.volume / exact_volume - 1)}
    if args.plot:
        plot_mesh2d(m.mesh2d, args.plot, title=f"lobed channel: {m.mesh2d.E} curved elements "
                    f"in x1-x2, N = {m.N}")
        info["plot"] = args.plot
    _emit(info, args.json)
    return 0


def _cmd_pump_peristaltic(args: argparse.Namespace) -> int:
    from micropump_env.pumps import PeristalticConfig
    from micropump_env.studies import run_peristaltic

    over = {k: v for k, v in (("W3", args.W3), ("nu", args.nu), ("omega", args.omega),
                              ("A", args.A), ("P", args.P)) if v is not None}
    cfg = PeristalticConfig(case=args.case, preset=args.preset, hold=args.hold,
                            dipole=args.dipole, **over, **_thermal_overrides(args))
    backend = _backend_env_kwargs("PeristalticPump-v0", {}, args.backend, args.device,
                                  args.dtype)
    _, out = run_peristaltic(cfg, args.periods, seed=args.seed, **backend)
    out.pop("seconds")
    _emit(out, args.json)
    return 0


def _cmd_pump_gear(args: argparse.Namespace) -> int:
    from micropump_env.studies import run_gear

    backend = _backend_env_kwargs("GearPump-v0", {}, args.backend, args.device, args.dtype)
    _, out = run_gear(args.preset, args.periods, seed=args.seed, **_thermal_overrides(args),
                      **backend)
    for k in ("seconds", "period_means"):
        out.pop(k)
    _emit(out, args.json)
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from micropump_env.studies import reproduce

    res = reproduce(args.preset, args.out, vtk=args.vtk, progress=not args.no_progress,
                    periods=args.periods)
    print(json.dumps({"report": f"{args.out}/report.md", "table2": {
        r["case"]: r["Q_over_a3omega"] for r in res["table2"]},
        "gear_Q_over_a3omega": res["gear"]["Q_over_a3omega"]}, indent=2))
    return 0


def _evaluator(args: argparse.Namespace):
    from agents.evaluators import make_evaluator

    if args.workers < 1:
        raise ValueError(f"--workers {args.workers}: must be a positive number of workers")
    return make_evaluator(args.evaluator, args.workers, args.scheduler)


def _start_drive(path: str | None):
    if path is None:
        return None
    from agents.cmaes import load_reported_drive

    return load_reported_drive(path, option="start")


def _cmd_optimize_cmaes(args: argparse.Namespace) -> int:
    from agents.drive_search import search_drive

    env_kwargs = _backend_env_kwargs(args.env, args.env_kwargs, args.backend, args.device,
                                     args.dtype)
    ev = _evaluator(args)
    try:
        out = search_drive(args.env, args.out, ev, budget=args.budget, K=args.K,
                           periods=args.periods, preset=args.preset, space=args.space,
                           sigma0=args.sigma0, popsize=args.popsize, restarts=args.restarts,
                           restart_mode=args.restart_mode, power_budget=args.power_budget,
                           noise=args.noise, scales=not args.no_scales, seed=args.seed,
                           env_kwargs=env_kwargs, start=_start_drive(args.x0),
                           resume=args.resume,
                           progress=not args.json and sys.stderr.isatty())
    finally:
        ev.close()
    if args.json:
        _print_json(out)
    else:
        print(f"best drive: {out['best_over_baseline']:.4g} x the paper's drive "
              f"(Q/(a^3 omega) {out['best_Q_over_a3omega']:.4f} against "
              f"{out['baseline_Q_over_a3omega']:.4f}), mean power "
              f"{out['best_mean_power_over_baseline']:.3g} x, {out['evaluations']} evaluations, "
              f"{out['restarts_used']} restarts\nparameters: {out['best_params']}\nplots: "
              f"{out['convergence_plot']}, {out['Q_plot']}")
    return 0


def _cmd_optimize_gradient(args: argparse.Namespace) -> int:
    from agents.gradient_search import search_gradient

    env_kwargs, device, dtype = _torch_backend(args, "the gradient search")
    out = search_gradient(args.env, args.out, budget=args.budget, K=args.K,
                          periods=args.periods, preset=args.preset, space=args.space,
                          seed=args.seed, env_kwargs=env_kwargs, device=device, dtype=dtype,
                          start=_start_drive(args.x0), checkpoint=args.checkpoint,
                          progress=not args.json and sys.stderr.isatty())
    if args.json:
        _print_json(out)
    else:
        print(f"best drive: {out['best_over_baseline']:.4g} x the paper's drive "
              f"(Q/(a^3 omega) {out['best_Q_over_a3omega']:.4f} against "
              f"{out['baseline_Q_over_a3omega']:.4f}), {out['evaluations']} evaluations "
              f"(episode + gradient), {out['wall_s']:.0f} s\nparameters: {out['best_params']}")
    return 0


def _cmd_optimize_open_loop(args: argparse.Namespace) -> int:
    from agents.open_loop import optimize_open_loop

    env_kwargs, device, dtype = _torch_backend(args, "open-loop control")
    out = optimize_open_loop(args.out, env_id=args.env, env_kwargs=env_kwargs,
                             intervals=args.intervals, budget=args.budget, seed=args.seed,
                             initial=args.initial, device=device, dtype=dtype,
                             checkpoint=args.checkpoint,
                             progress=not args.json and sys.stderr.isatty())
    if args.json:
        _print_json(out)
    else:
        print(f"open-loop actions: return {out['return']:.4f} = {out['over_baseline']:.3g} x "
              f"the paper's wave ({out['baseline_return']:.4f}), {out['evaluations']} "
              f"evaluations, {out['wall_s']:.0f} s\nactions: {args.out}/actions.json, "
              f"figure: {out['figure']}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from agents.sweep import check_grid, parse_grid, point_label, run_sweep

    grid = parse_grid(args.grid)
    check_grid(args.env, grid)
    base = _backend_env_kwargs(args.env, {"preset": args.preset}, args.backend, args.device,
                               args.dtype)
    ev = _evaluator(args)
    try:
        # in this process: the CSV grows point by point; in parallel: a batch per round of workers
        rows = run_sweep(args.env, grid, args.out, ev, periods=args.periods,
                         base_kwargs=base,
                         batch=args.workers if args.evaluator in ("pool", "dask") else 1)
    finally:
        ev.close()
    plot = os.path.join(args.out, "sweep.png")
    print(json.dumps({"csv": os.path.join(args.out, "sweep.csv"),
                      "plot": plot if os.path.exists(plot) else None,
                      "rows": [{k: None if isinstance(v, float) and v != v else v
                                for k, v in r.items()} for r in rows]}, indent=2))
    failed = [r for r in rows if not r["ok"]]
    if failed:
        names = list(grid)
        print(f"micropump: error: {len(failed)} of {len(rows)} sweep points failed: "
              + "; ".join(f"{point_label(r, names)} ({r['error']})" for r in failed)
              + f"; every point is in {args.out}/sweep.csv", file=sys.stderr)
        return 2
    return 0


def _train_backends(values: list[str] | None) -> tuple[str, str | None]:
    """The RL library (default sb3) and the simulator's array backend (None: not given) of
    train's ``--backend`` values, each of them given at most once."""
    library = [v for v in values or [] if v in RL_BACKENDS]
    array = [v for v in values or [] if v in ARRAY_BACKENDS]
    for kind in (library, array):
        if len(set(kind)) > 1:
            raise ValueError(f"--backend {' and --backend '.join(kind)}: give one of "
                             f"{', '.join(RL_BACKENDS if kind is library else ARRAY_BACKENDS)}")
    return (library[0] if library else "sb3"), (array[0] if array else None)


def _cmd_train(args: argparse.Namespace) -> int:
    from agents.rl import train

    verbose = 0 if args.json else 1
    library, array = _train_backends(args.backend)
    if library == "rllib" and args.algo != "ppo":
        raise ValueError(f"--backend rllib: trains ppo only (got {args.algo})")
    from agents.rllib import is_rllib_folder

    rllib_resume = args.resume is not None and is_rllib_folder(args.resume)
    if library == "sb3" and not rllib_resume and (args.address is not None
                                                  or args.env_runners):
        raise ValueError("--address and --env-runners: with --backend rllib only")
    if args.resume is not None and (array, args.device, args.dtype) != (None, None, None):
        raise ValueError(f"{_given_backend(array, args.device, args.dtype)} and --resume: a "
                         "resumed training runs on the simulator backend of its meta.json "
                         "(env_kwargs); leave the backend flags out")
    if args.resume is not None:
        if rllib_resume:
            from agents.rllib import resume_rllib

            meta = resume_rllib(args.resume, steps=args.steps, address=args.address,
                                progress=not args.json)
            _print_json({**meta, "model": f"{args.resume}/checkpoint"})
            return 0
        from agents.rl import resume

        meta = resume(args.resume, steps=args.steps, verbose=verbose)
        _print_json({**meta, "model": f"{args.resume}/model.zip"})
        return 0
    hp = None
    if args.hyperparams is not None:
        from agents.hyperparams import default_file, load_hyperparams

        path = default_file(args.algo) if args.hyperparams == "default" else args.hyperparams
        hp = load_hyperparams(path, args.env)
    from agents.evaluators import (
        DEFAULT_PRESET,
        check_env_id,
        check_env_kwargs,
        check_preset,
        check_seed,
        one_value,
    )

    check_env_id(args.env)
    check_seed(args.seed)
    env_kwargs = check_env_kwargs(args.env, args.env_kwargs)
    env_kwargs["preset"] = check_preset(one_value(env_kwargs, "preset", args.preset,
                                                  DEFAULT_PRESET, "preset"))
    case = one_value(env_kwargs, "case", args.case, None, "case")
    if case is not None:
        env_kwargs["case"] = case
    env_kwargs = _backend_env_kwargs(args.env, env_kwargs, array, args.device, args.dtype)
    if library == "rllib":
        if env_kwargs.get("backend", "numpy") != "numpy":
            raise ValueError("--backend rllib and --backend torch: RLlib training steps its "
                             "env runners on the numpy simulator only; train on torch with "
                             "stable-baselines3 (leave out --backend rllib)")
        return _train_rllib(args, env_kwargs, hp)
    residual = None
    if args.residual is not None:
        from agents.residual import drive_spec

        residual = drive_spec(args.residual, args.env, env_kwargs, scale=args.residual_scale)
    meta = train(args.algo, args.env, args.steps, args.out, n_envs=args.n_envs,
                 vec_env=args.vec_env, seed=args.seed, env_kwargs=env_kwargs,
                 verbose=verbose, hyperparams=hp, residual=residual)
    _print_json({**meta, "model": f"{args.out}/model.zip"})
    return 0


def _train_rllib(args: argparse.Namespace, env_kwargs: dict, hp: dict | None) -> int:
    from agents.rl import DEFAULT_N_ENVS, DEFAULT_STEPS
    from agents.rllib import train_rllib

    if args.residual is not None:
        raise ValueError("--residual: with --backend sb3 only")
    hp = hp or {}
    steps = args.steps or hp.get("n_timesteps") or DEFAULT_STEPS
    n_envs = args.n_envs or hp.get("n_envs") or DEFAULT_N_ENVS
    meta = train_rllib(args.env, steps, args.out, n_envs, seed=args.seed,
                       env_kwargs={**hp.get("env_kwargs", {}), **env_kwargs},
                       address=args.address, num_env_runners=args.env_runners,
                       hyperparams=hp or None, progress=not args.json)
    _print_json({**meta, "model": f"{args.out}/checkpoint"})
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from agents.evaluators import check_seed
    from agents.rllib import is_rllib_folder

    check_seed(args.seed)
    if os.path.isdir(args.model) and is_rllib_folder(args.model):
        from agents.rllib import evaluate_rllib as evaluate
    else:
        from agents.rl import evaluate
    res = evaluate(args.model, args.episodes, seed=args.seed,
                   env_kwargs=_evaluate_env_kwargs(args), drive=args.drive)
    if args.json:
        _print_json(res)
        return 0
    line = (f"mean return {res['mean_return']:.4f} +- {res['std_return']:.4f} over "
            f"{res['episodes']} episodes: {res['over_baseline']:.3f} x the paper's drive "
            f"({res['baseline_return']:.4f} on the same episodes)")
    if "cmaes_return" in res:
        line += f", {res['over_cmaes']:.3f} x the CMA-ES drive ({res['cmaes_return']:.4f})"
    print(line)
    return 0


def _evaluate_env_kwargs(args: argparse.Namespace):
    """``--env-kwargs`` of evaluate with ``--backend``, ``--device``, ``--dtype`` in it: they
    replace the training's (``--backend`` all three: a device or dtype not given is the
    default's), one value each where ``--env-kwargs`` names them too."""
    flags = {"backend": args.backend, "device": args.device, "dtype": args.dtype}
    if all(v is None for v in flags.values()) or not isinstance(args.env_kwargs,
                                                                (dict, type(None))):
        return args.env_kwargs
    from agents.evaluators import one_value

    kw = dict(args.env_kwargs or {})
    for name, value in flags.items():
        if value is not None:
            one_value(kw, name, value, None, name)
            kw[name] = value
    if "backend" in kw:
        kw.setdefault("device", None)
        kw.setdefault("dtype", BACKEND_DEFAULTS["dtype"])
        _check_backend(kw)
    return kw


def _cmd_leaderboard(args: argparse.Namespace) -> int:
    from agents.leaderboard import build

    runs = [r for pattern in args.runs for r in sorted(glob.glob(pattern)) or [pattern]]
    table = build(runs, args.out, progress=not args.json)
    if args.variants:
        from agents.evaluators import env_ids
        from agents.leaderboard import Protocol, variant_references
        from solvers.io import write_atomic

        refs = variant_references(env_ids(), Protocol(), os.path.join(args.out, "evaluations"),
                                  progress=not args.json)
        write_atomic(os.path.join(args.out, "references.json"),
                     json.dumps(refs, indent=1, sort_keys=True) + "\n")
    if args.page:
        _replace_table(args.page, os.path.join(args.out, "leaderboard.md"))
    if args.json:
        _print_json(table)
        return 0
    n = sum(len(t["entries"]) for t in table["tasks"].values())
    print(f"{n} entries over {len(table['tasks'])} tasks ({len(table['skipped'])} runs not on "
          f"the table): {args.out}/leaderboard.md" + (f", {args.page}" if args.page else ""))
    return 0


LEADERBOARD_BEGIN, LEADERBOARD_END = "<!-- leaderboard:begin -->", "<!-- leaderboard:end -->"


def _replace_table(page: str, table_md: str) -> None:
    """The text between the page's leaderboard markers replaced by the generated table."""
    from solvers.io import write_atomic

    with open(page) as f:
        text = f.read()
    if LEADERBOARD_BEGIN not in text or LEADERBOARD_END not in text:
        raise ValueError(f"page={page}: needs the markers {LEADERBOARD_BEGIN} and "
                         f"{LEADERBOARD_END} around the table")
    with open(table_md) as f:
        body = f.read()
    head, rest = text.split(LEADERBOARD_BEGIN, 1)
    tail = rest.split(LEADERBOARD_END, 1)[1]
    write_atomic(page, f"{head}{LEADERBOARD_BEGIN}\n{body}{LEADERBOARD_END}{tail}")


# -- the parser ---------------------------------------------------------------------------------
def _add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print a JSON object")


def _add_preset(p: argparse.ArgumentParser, default: str | None = "reduced") -> None:
    """``--preset``; ``default`` None where ``--env-kwargs`` may give it too (the command
    takes it from there, refuses two different values, and defaults to reduced)."""
    p.add_argument("--preset", default=default, choices=["reduced", "paper"],
                   help="resolution: reduced (default, for learning) or paper (reproduction)")


def _add_evaluator_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--evaluator", default="serial", choices=list(EVALUATORS),
                   help="where evaluations run: serial (default), pool (local processes), "
                        "dask, or batched (a population stepped in lockstep in this process)")
    p.add_argument("--workers", type=int, default=2, help="pool / LocalCluster workers")
    p.add_argument("--scheduler", help="address of a running Dask scheduler (dask evaluator)")


def _add_backend_args(p: argparse.ArgumentParser, gradient: bool = False,
                      backend: bool = True) -> None:
    """``--backend``, ``--device`` and ``--dtype``: where the simulator's numbers live
    (``solvers.backend``), None when not given (a numpy run gets no extra argument).
    ``gradient``: the command takes gradients through the simulator (torch its only backend);
    ``backend`` False: the command names ``--backend`` itself (train)."""
    if gradient:
        p.add_argument("--backend", choices=list(ARRAY_BACKENDS),
                       help="array backend of the simulator: torch (default and needed: the "
                            "gradient is taken by reverse mode through it)")
    elif backend:
        p.add_argument("--backend", choices=list(ARRAY_BACKENDS),
                       help="array backend of the simulator: numpy (default; numba kernels) "
                            "or torch (differentiable, the numpy numbers to round-off, on a "
                            "CPU or CUDA device; what it does not step yet is refused with "
                            "the reason: docs/gradients.md)")
    torch_note = "" if gradient else " (with --backend torch)"
    p.add_argument("--device", metavar="DEVICE",
                   help=f"torch device of the simulator: cpu (default), cuda, cuda:1, ..."
                        f"{torch_note}")
    p.add_argument("--dtype", choices=list(DTYPES),
                   help=f"floating point of the simulator: float64 (default) or float32"
                        f"{torch_note}")


def _add_thermal_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--kT", type=float, help="thermal energy per unit density, um^5/s^2 "
                   "(default 0: no Brownian motion)")
    g.add_argument("--peclet", type=float, help="Peclet number drive force x a / kT instead "
                   "of --kT (see `micropump thermal units`)")
    p.add_argument("--seed", type=int, default=0, help="seed of the thermal noise (default 0)")


def _add_validate(sub) -> None:
    v = sub.add_parser("validate", help="verification runs against exact solutions")
    vs = v.add_subparsers(dest="case", required=True)
    vp = vs.add_parser("poiseuille", help="slit and 6 x 4 duct Poiseuille flow: max relative "
                       "error against the exact (series) solution")
    _add_json(vp)
    vp.add_argument("--march", action="store_true",
                    help="time-march to steady state instead of the steady Stokes solve")
    vp.add_argument("--N", type=int, default=8, help="duct polynomial order (default 8)")
    vp.add_argument("--N-slit", type=int, default=6, help="slit polynomial order (default 6)")
    vp.add_argument("--elements", type=int, nargs=2, default=(7, 6), metavar=("K2", "K3"),
                    help="duct elements across x2 and x3 (default 7 6)")
    vp.add_argument("--ratio", type=float, default=0.25,
                    help="geometric grading ratio toward the duct walls (default 0.25)")
    vp.set_defaults(func=_cmd_validate_poiseuille)
    vt = vs.add_parser("table1", help="the paper's Table 1: two particles held fixed in a "
                       "pressure-driven channel; restoring forces and torques vs the paper")
    _add_json(vt)
    vt.add_argument("--resolution", default="default", choices=["coarse", "default", "fine"],
                    help="N = 3, 4 (default, meets the tolerances) or 6 on ~1 um elements")
    vt.add_argument("--dipole", default="stresslet", choices=["none", "torque", "stresslet"],
                    help="FCM dipole terms (default: torque and stresslet iteration)")
    vh = vs.add_parser("thermal", help="thermal noise: velocity covariance against the FCM "
                       "mobility (duct), diffusion in a periodic box, wall-normal density "
                       "between walls with and without the Ito drift")
    vh.add_argument("--quick", action="store_true", help="half the samples (about a minute)")
    vh.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    _add_json(vh)
    vh.set_defaults(func=_cmd_validate_thermal)
    vt.add_argument("--t-max", type=float, default=40.0,
                    help="longest march to steady state, s (default 40)")
    vt.set_defaults(func=_cmd_validate_table1)


def _add_mesh(sub) -> None:
    m = sub.add_parser("mesh", help="build and draw meshes")
    ms = m.add_subparsers(dest="kind", required=True)
    ml = ms.add_parser("lobed", help="the gear pump's lobed channel (curved elements)")
    ml.add_argument("--plot", metavar="FILE.png", help="draw elements and GLL points")
    ml.add_argument("--N", type=int, default=6, help="polynomial order (default 6)")
    ml.add_argument("--L1", type=float, default=19.0, help="channel length, um (default 19)")
    ml.add_argument("--W2", type=float, default=6.0, help="channel width x2, um (default 6)")
    ml.add_argument("--W3", type=float, default=4.0, help="channel depth x3, um (default 4)")
    ml.add_argument("--cavity", type=float, nargs=3, action="append", metavar=("XC", "YC", "R"),
                    help="a cylindrical cavity (repeatable); default two lobes of radius 3.5 "
                    "centred at x2 = +-2.25 at mid-channel")
    _add_json(ml)
    ml.set_defaults(func=_cmd_mesh_lobed)


def _add_pump(sub) -> None:
    pu = sub.add_parser("pump", help="run a pump with the paper's drive")
    pus = pu.add_subparsers(dest="pump", required=True)
    pp = pus.add_parser("peristaltic", help="the peristaltic pump (the paper's Table 2)")
    pp.add_argument("--case", default="II", help="I, II, III, IV or V (default II)")
    pp.add_argument("--periods", type=int, default=3,
                    help="drive periods; Q is averaged over all but the first (default 3; "
                         "inertial case I: at least 12, averaged after the fourth)")
    _add_preset(pp)
    pp.add_argument("--hold", default="trap", choices=["trap", "penalty", "free"],
                    help="what holds the particles in x1 and x3 (default trap)")
    pp.add_argument("--dipole", default="torque", choices=["none", "torque", "stresslet"])
    pp.add_argument("--W3", type=float, help="channel width in x3, um (default 4)")
    pp.add_argument("--nu", type=float, help="kinematic viscosity, um^2/s (default: case)")
    pp.add_argument("--omega", type=float, help="drive frequency, rad/s (default: case)")
    pp.add_argument("--A", type=float, help="target amplitude, um (default 1.5)")
    pp.add_argument("--P", type=float, help="drive amplitude (default: calibrated for A)")
    _add_thermal_args(pp)
    _add_backend_args(pp)
    _add_json(pp)
    pp.set_defaults(func=_cmd_pump_peristaltic)
    pg = pus.add_parser("gear", help="the gear pump (the paper's Figure 9)")
    pg.add_argument("--periods", type=int, default=3, help="drive periods (default 3)")
    _add_thermal_args(pg)
    _add_preset(pg)
    _add_backend_args(pg)
    _add_json(pg)
    pg.set_defaults(func=_cmd_pump_gear)


def _add_thermal(sub) -> None:
    th = sub.add_parser("thermal", help="thermal noise: physical units, flux against the "
                        "Peclet number")
    ths = th.add_subparsers(dest="what", required=True)
    tu = ths.add_parser("units", help="kT in the solver's units and the Peclet number of a "
                        "peristaltic case for a physical temperature, viscosity and density")
    tu.add_argument("--temperature", type=float, default=300.0, help="K (default 300)")
    tu.add_argument("--viscosity", type=float, default=1e-3,
                    help="dynamic viscosity, Pa s (default 1e-3, water)")
    tu.add_argument("--density", type=float, default=1000.0,
                    help="fluid density, kg/m^3 (default 1000)")
    tu.add_argument("--case", default="V", help="peristaltic case I-V (default V)")
    _add_preset(tu)
    _add_json(tu)
    tu.set_defaults(func=_cmd_thermal_units)
    tf = ths.add_parser("flux", help="net flux Q/(a^3 omega) of the paper's wave (and CMA-ES "
                        "drives) against the Peclet number, with confidence intervals from "
                        "independent seeds")
    tf.add_argument("--case", default="II", help="peristaltic case I-V (default II)")
    tf.add_argument("--peclet", type=float, nargs="+", default=[float("inf"), 300, 100, 30],
                    help="Peclet numbers (inf: no noise; default inf 300 100 30)")
    tf.add_argument("--drive", action="append", metavar="NAME=BEST.json",
                    help="also a CMA-ES drive (K = 3 wave space), e.g. "
                         "cmaes=results/cmaes/wave-K3_caseII_400ev/best.json")
    tf.add_argument("--seeds", type=int, default=8, help="episodes per point (default 8)")
    tf.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    tf.add_argument("--periods", type=int, default=4, help="periods per episode, the first "
                    "not averaged (default 4)")
    tf.add_argument("--steps-per-period", type=int, help="fluid steps per period (default: "
                    "the preset's)")
    _add_preset(tf)
    _add_backend_args(tf)
    tf.add_argument("--out", help="write the result as JSON here")
    tf.add_argument("--plot", metavar="FILE.png", help="draw Q against Pe")
    _add_json(tf)
    tf.set_defaults(func=_cmd_thermal_flux)


def _add_reproduce(sub) -> None:
    rp = sub.add_parser("reproduce", help="run the paper's pump studies (Table 2, Figures 5, "
                        "7, 9) and write a Markdown report with figures")
    _add_preset(rp)
    rp.add_argument("--out", default="reproduce", help="output folder (default ./reproduce)")
    rp.add_argument("--vtk", action="store_true", help="also write flow fields as VTK files")
    rp.add_argument("--periods", type=int, default=4, help="periods per run (default 4)")
    rp.add_argument("--no-progress", action="store_true", help="no progress bar")
    rp.set_defaults(func=_cmd_reproduce)


def _add_optimize(sub) -> None:
    op = sub.add_parser("optimize", help="search drives that pump more than the baseline")
    ops_ = op.add_subparsers(dest="method", required=True)
    oc = ops_.add_parser("cmaes", help="CMA-ES over Fourier waveforms and phases")
    oc.add_argument("--env", default="PeristalticPump-v0", help="environment id")
    oc.add_argument("--env-kwargs", type=json.loads, default={}, metavar="JSON",
                    help='environment arguments, e.g. \'{"case": "II", "peclet": 30}\'')
    oc.add_argument("--x0", metavar="BEST.json", help="start the search at an earlier run's "
                    "reported drive (default: the paper's drive)")
    oc.add_argument("--budget", type=int, default=64, help="evaluations (default 64)")
    oc.add_argument("--K", type=int, default=1, help="harmonics per particle (default 1)")
    oc.add_argument("--periods", type=int, default=2, help="periods per evaluation (default 2)")
    oc.add_argument("--sigma0", type=float, default=1.0,
                    help="initial step size, a multiple of the per-parameter scales (default 1)")
    oc.add_argument("--popsize", type=int, help="population size (default pycma's)")
    oc.add_argument("--restarts", type=int, default=0, help="restarts (default 0)")
    oc.add_argument("--restart-mode", default="ipop", choices=list(RESTART_MODES),
                    help="IPOP (population doubled) or BIPOP (alternating with small "
                         "populations) restarts (default ipop)")
    oc.add_argument("--space", default="auto", choices=["auto", *SPACES],
                    help="search space: wave (shared travelling-wave waveform, phase step, "
                         "per-particle offsets, saturation) or fourier (per-particle "
                         "harmonics); auto: wave for the peristaltic pump, fourier for the "
                         "gear (default auto)")
    oc.add_argument("--power-budget", type=float, metavar="X",
                    help="mean-power budget, a multiple of the baseline's mean power "
                         "(default: none, only the force bound)")
    oc.add_argument("--no-scales", action="store_true",
                    help="one step size for every parameter instead of per-parameter scales "
                         "(then --sigma0 about 0.25)")
    oc.add_argument("--noise", action="store_true",
                    help="random start perturbation per evaluation, with pycma's noise "
                         "handling (default: fixed seed, deterministic)")
    _add_preset(oc, default=None)
    oc.add_argument("--seed", type=int, default=1, help="random seed of the search (default 1)")
    oc.add_argument("--out", default="cmaes_run", help="output folder (default ./cmaes_run)")
    oc.add_argument("--resume", action="store_true", help="continue the run in --out")
    oc.add_argument("--json", action="store_true",
                    help="print the result as a JSON object (default: a readable summary)")
    _add_evaluator_args(oc)
    _add_backend_args(oc)
    oc.set_defaults(func=_cmd_optimize_cmaes)
    og = ops_.add_parser("gradient", help="L-BFGS-B with the exact gradient through the "
                         "simulator (torch backend; the CMA-ES drive space and objective)")
    og.add_argument("--env", default="PeristalticPump-v0", help="environment id")
    og.add_argument("--env-kwargs", type=json.loads, default={}, metavar="JSON",
                    help='environment arguments, e.g. \'{"case": "V"}\'')
    og.add_argument("--x0", metavar="BEST.json", help="start at an earlier run's reported "
                    "drive (default: the paper's drive)")
    og.add_argument("--budget", type=int, default=32,
                    help="evaluations, each an episode and its gradient (default 32)")
    og.add_argument("--K", type=int, default=3, help="harmonics (default 3)")
    og.add_argument("--periods", type=int, default=2, help="periods per evaluation (default 2)")
    og.add_argument("--space", default="auto", choices=["auto", *SPACES],
                    help="search space, as for optimize cmaes (default auto: wave for the "
                         "peristaltic pump)")
    _add_preset(og, default=None)
    og.add_argument("--seed", type=int, default=1,
                    help="seed of the start jitter of every evaluation (default 1)")
    _add_backend_args(og, gradient=True)
    og.add_argument("--checkpoint", action="store_true", help=CHECKPOINT_HELP)
    og.add_argument("--out", default="gradient_run", help="output folder (default "
                    "./gradient_run)")
    og.add_argument("--json", action="store_true",
                    help="print the result as a JSON object (default: a readable summary)")
    og.set_defaults(func=_cmd_optimize_gradient)
    ol = ops_.add_parser("open-loop", help="a free action per particle per control interval "
                         "of one episode, by L-BFGS-B with the exact gradient (torch backend)")
    ol.add_argument("--env", default="PeristalticPump-v0", help="environment id")
    ol.add_argument("--env-kwargs", type=json.loads, default={}, metavar="JSON",
                    help='environment arguments, e.g. \'{"case": "V"}\'')
    ol.add_argument("--intervals", type=int, default=64,
                    help="control intervals of the episode (default 64, the horizon)")
    ol.add_argument("--budget", type=int, default=20,
                    help="evaluations, each an episode and its gradient (default 20)")
    ol.add_argument("--initial", default="wave", metavar="wave|zero|BEST.json",
                    help="initial actions: the paper's wave, zero, or the drive of a best.json "
                         "of optimize cmaes/gradient (default wave)")
    ol.add_argument("--seed", type=int, default=0, help="reset seed of the episode (default 0)")
    _add_backend_args(ol, gradient=True)
    ol.add_argument("--checkpoint", action="store_true", help=CHECKPOINT_HELP)
    ol.add_argument("--out", default="open_loop_run", help="output folder (default "
                    "./open_loop_run)")
    ol.add_argument("--json", action="store_true",
                    help="print the result as a JSON object (default: a readable summary)")
    ol.set_defaults(func=_cmd_optimize_open_loop)


def _add_sweep(sub) -> None:
    sw = sub.add_parser("sweep", help="parameter study with the paper's drive (CSV + plot)")
    sw.add_argument("--env", default="PeristalticPump-v0", help="environment id")
    sw.add_argument("--grid", nargs="+", required=True, metavar="NAME=v1,v2",
                    help="grid axes, e.g. nu=1,10 W3=4,8 (any pump parameter)")
    sw.add_argument("--periods", type=int, default=2, help="periods per point (default 2)")
    _add_preset(sw)
    sw.add_argument("--out", default="sweep_run", help="output folder (default ./sweep_run)")
    _add_evaluator_args(sw)
    _add_backend_args(sw)
    sw.set_defaults(func=_cmd_sweep)


def _add_rl(sub) -> None:
    tr = sub.add_parser("train", help="train a stable-baselines3 agent (needs the rl extra)")
    tr.add_argument("algo", choices=["ppo", "sac", "apg"],
                    help="ppo or sac (stable-baselines3 or RLlib), or apg: an MLP policy "
                         "trained by gradients through the simulator (torch; its own "
                         "options: micropump train apg --help)"),
    tr.add_argument("--env", default="PeristalticPump-v0", help="environment id")
    tr.add_argument("--steps", type=int, help="environment steps (default: the "
                    "hyperparameter file's n_timesteps, else 4096; with --resume the new total)")
    tr.add_argument("--n-envs", type=int, help="parallel environments (default: the "
                    "hyperparameter file's n_envs, else 2)")
    tr.add_argument("--case", help="peristaltic case I-V (default: the env's, II)")
    tr.add_argument("--env-kwargs", type=json.loads, default={}, metavar="JSON",
                    help='further environment arguments, e.g. \'{"peclet": 30}\'')
    tr.add_argument("--hyperparams", metavar="FILE", help="RL Baselines3 Zoo YAML file (the "
                    "entry of --env), or 'default' for the project's "
                    "(agents/hyperparams/ALGO.yml)")
    tr.add_argument("--resume", metavar="DIR", help="continue the training in DIR from its "
                    "latest checkpoint (normalization statistics and SAC replay buffer "
                    "included; the other options are those of the run)")
    tr.add_argument("--vec-env", default="batched", choices=list(VEC_ENVS),
                    help="how the environments run: batched (default: all pumps stepped in "
                         "lockstep in this process), subproc (one process each) or dummy")
    tr.add_argument("--backend", action="append", choices=[*RL_BACKENDS, *ARRAY_BACKENDS],
                    help="the RL library: sb3 (default: stable-baselines3 in this process) or "
                    "rllib (Ray RLlib PPO: a local Ray instance, or a cluster with --address); "
                    "and the simulator's array backend: numpy (default) or torch (with sb3; "
                    "the numpy numbers to round-off, on a CPU or CUDA device: "
                    "docs/gradients.md); give the flag twice for both, e.g. --backend sb3 "
                    "--backend torch")
    _add_backend_args(tr, backend=False)
    tr.add_argument("--address", help="with --backend rllib: 'auto' or HOST:PORT of a running "
                    "Ray cluster (default: start a local instance)")
    tr.add_argument("--env-runners", type=int, default=0, help="with --backend rllib: Ray "
                    "env-runner actors, each stepping --n-envs batched pumps (default 0: "
                    "sample in the driver)")
    tr.add_argument("--residual", metavar="BEST.json", help="residual policy: the actions "
                    "are corrections to this CMA-ES drive (K = 3 travelling-wave space), the "
                    "total clipped to the force bound (agents/residual.py)")
    tr.add_argument("--residual-scale", type=float, default=1.0, help="force of a policy "
                    "action of 1 with --residual, in units of the force bound (default 1)")
    _add_preset(tr, default=None)
    tr.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    tr.add_argument("--out", default="rl_run", help="output folder (default ./rl_run)")
    tr.add_argument("--json", action="store_true", help="quiet training, JSON summary")
    tr.set_defaults(func=_cmd_train)
    ev = sub.add_parser("evaluate", help="evaluate a trained model against the baseline")
    ev.add_argument("model", help="folder written by `micropump train` (or its model.zip)")
    ev.add_argument("--episodes", type=int, default=1, help="episodes (default 1)")
    ev.add_argument("--seed", type=int, default=123, help="episode k is reset with seed + k "
                    "(default 123)")
    ev.add_argument("--env-kwargs", type=json.loads, default=None, metavar="JSON",
                    help="change the training configuration, e.g. '{\"case\": \"V\"}'")
    ev.add_argument("--drive", metavar="BEST.json", help="also play this CMA-ES drive (in the "
                    "search space its best.json records, else K = 3 travelling wave) on the "
                    "same episodes")
    ev.add_argument("--backend", choices=list(ARRAY_BACKENDS),
                    help="array backend of the simulator for these episodes: numpy or torch "
                         "(default: the training's); a device or dtype not given with it is "
                         "the default's (cpu, float64)")
    ev.add_argument("--device", metavar="DEVICE", help="torch device of the simulator "
                    "(cpu, cuda, cuda:1, ...; default: the training's)")
    ev.add_argument("--dtype", choices=list(DTYPES), help="floating point of the simulator: "
                    "float64 or float32 (torch only; default: the training's)")
    _add_json(ev)
    ev.set_defaults(func=_cmd_evaluate)
    lb = sub.add_parser("leaderboard", help="score training folders on the leaderboard's "
                        "held-out episodes and write the table (docs/leaderboard.md)")
    lb.add_argument("runs", nargs="+", metavar="RUN", help="folders written by `micropump "
                    "train` (glob patterns are expanded)")
    lb.add_argument("--out", required=True, help="folder for leaderboard.json, leaderboard.md "
                    "and the evaluations (reused while model, drive and protocol are unchanged)")
    lb.add_argument("--page", help="also put the table between the leaderboard markers of "
                    "this Markdown page")
    lb.add_argument("--variants", action="store_true", help="also the reference returns of "
                    "every registered id on its held-out episodes (OUT/references.json, what "
                    "`python -m micropump_env.task_pages --references` puts on the task pages)")
    _add_json(lb)
    lb.set_defaults(func=_cmd_leaderboard)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="micropump", description="Colloidal micro-pump "
                                "simulation: solver validation, meshes, pumps, reproduction of "
                                "the paper's studies, drive optimization and RL.")
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_add_validate, _add_mesh, _add_pump, _add_thermal, _add_reproduce,
                _add_optimize, _add_sweep, _add_rl):
        add(sub)
    return p


def _interrupted(args: argparse.Namespace) -> str:
    """What an interrupted command leaves, in one line."""
    out = getattr(args, "out", None)
    if out and os.path.isdir(out) and any(not n.startswith(".") for n in os.listdir(out)):
        more = (" (continue with --resume and the same arguments)"
                if getattr(args, "method", None) == "cmaes" else "")
        return f"micropump: interrupted; partial results in {out}{more}"
    return "micropump: interrupted; no results written"


def _one_line(msg: str) -> str:
    return " ".join(line.strip() for line in msg.splitlines() if line.strip())


def _os_error(exc: OSError) -> str:
    """One line for a failed file operation, naming the path."""
    if exc.filename is not None and exc.strerror:
        where = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
        return f"{where}: {exc.strerror}"
    return str(exc) or type(exc).__name__


INTERRUPT_GRACE_SECONDS = 2.0  # a repeated SIGINT/SIGTERM this soon after the first: ignored
STOP_SIGNALS = ("SIGINT", "SIGTERM")  # both stop a command as Ctrl-C does


class _StopSignals:
    """main's handlers of SIGINT and SIGTERM while a command runs. The first of either raises
    KeyboardInterrupt (the command saves what it has, as on Ctrl-C) and is recorded
    (``signum``: main's exit status is 128 + it, 130 or 143); repeats within
    ``INTERRUPT_GRACE_SECONDS`` of it, or once main prints its line (``quiet``), are ignored,
    so that the first one's clean-up runs to its end (three Ctrl-C in a row stop the command
    once); a later one interrupts the clean-up as well. A signal ignored when main starts
    (nohup, a background job) stays ignored; outside the main thread nothing is installed."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.first_at = 0.0
        self.quiet = False
        self._saved: dict = {}

    def install(self) -> None:
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread():
            return
        for name in STOP_SIGNALS:
            sig = getattr(signal, name, None)
            if sig is None or signal.getsignal(sig) is signal.SIG_IGN:
                continue
            self._saved[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame) -> None:
        import time

        now = time.monotonic()
        if self.signum is None:
            self.signum, self.first_at = signum, now
            raise KeyboardInterrupt
        if self.quiet or now - self.first_at < INTERRUPT_GRACE_SECONDS:
            return
        raise KeyboardInterrupt

    def status(self) -> int:
        """The exit status of an interrupted command: 128 + the signal, 130 for a Ctrl-C that
        came as a KeyboardInterrupt alone."""
        import signal

        return 128 + self.signum if self.signum is not None else 128 + signal.SIGINT

    def restore(self, keep_ignoring: bool = False) -> None:
        """The handlers from before ``install``; with ``keep_ignoring``, SIG_IGN instead (the
        process is about to exit: a late Ctrl-C would print a traceback from the interpreter's
        shut-down)."""
        import signal

        for sig, prev in self._saved.items():
            signal.signal(sig, signal.SIG_IGN if keep_ignoring
                          else signal.SIG_DFL if prev is None else prev)
        self._saved = {}


def _apg_parser() -> argparse.ArgumentParser:
    """``micropump train apg``: agents.apg's options."""
    from agents import apg

    p = argparse.ArgumentParser(prog="micropump train apg",
                                description="train an MLP policy by backpropagation through "
                                "the simulator (analytic policy gradient over a few control "
                                "intervals; the torch backend; docs/gradients.md)")
    apg.add_arguments(p)
    p.set_defaults(func=_cmd_train_apg)
    return p


def _cmd_train_apg(args: argparse.Namespace) -> int:
    from agents import apg

    out = apg.run_from_args(args)
    if args.json:
        _print_json(out)
    else:
        final = out.get("final_eval") or {}
        reached = out.get("reached")
        print(f"APG: {out['steps_done']} env steps in {out['wall_s']:.0f} s; final "
              f"{final.get('over_baseline', float('nan')):.3g} x the paper's drive"
              + (f"; {reached['target']:g}x first at {reached['env_steps']} steps "
                 f"({reached['wall_s']:.0f} s)" if reached else "") + f"\nrun: {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the command of ``argv`` (None: ``sys.argv``, the console script); returns the exit
    status: 0, 2 for a refused input or an unwritable output (one line on stderr, no
    traceback, the library's parameter names as flags: ``flag_message``), 130 after Ctrl-C
    and 143 after SIGTERM (the same: what the command finished is saved, and the line says
    where; see ``_StopSignals``). With ``--json``, stdout holds
    the JSON object only: whatever else the command prints goes to stderr. After an
    interruption of the console script (``argv`` None) SIGINT and SIGTERM stay ignored
    until the process exits; a call with an ``argv`` list gets its old handlers back."""
    import contextlib

    from solvers.io import is_interrupt

    global _json_stdout
    words = sys.argv[1:] if argv is None else list(argv)
    if words[:2] == ["train", "apg"]:  # its own options (agents.apg), as `micropump train apg`
        args = _apg_parser().parse_args(words[2:])
    else:
        args = build_parser().parse_args(argv)
    stop, saved_json, interrupted = _StopSignals(), _json_stdout, False
    stop.install()
    try:
        with contextlib.ExitStack() as quiet_stdout:
            if getattr(args, "json", False):
                _json_stdout = sys.stdout
                quiet_stdout.enter_context(contextlib.redirect_stdout(sys.stderr))
            try:
                return int(args.func(args) or 0)
            except SystemError as exc:  # Ctrl-C inside a numba kernel: a SystemError
                if is_interrupt(exc):
                    raise KeyboardInterrupt from exc
                raise
    except KeyboardInterrupt:
        stop.quiet = interrupted = True
        print(f"\n{_interrupted(args)}", file=sys.stderr)
        return stop.status()
    except (ValueError, KeyError) as exc:
        msg = _backend_context(args, flag_message(str(exc)))
        print(_one_line(f"micropump: error: {msg}"), file=sys.stderr)
        return 2
    except OSError as exc:  # a result in the way, an output folder below a file, read-only...
        print(_one_line(f"micropump: error: {flag_message(_os_error(exc))}"), file=sys.stderr)
        return 2
    finally:
        _json_stdout = saved_json
        stop.restore(keep_ignoring=interrupted and argv is None)


if __name__ == "__main__":
    sys.exit(main())
