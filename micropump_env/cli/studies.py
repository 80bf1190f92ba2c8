"""The commands of the solver's checks and the paper's studies: ``validate``, ``mesh``,
``pump``, ``thermal``, ``reproduce``, ``sweep``."""

from __future__ import annotations

import argparse
import json
import os
import sys

from ..registration import BASE_ID, GEAR_ID
from .contract import Command, Length, RunFolder, one_line, print_json, strict_json
from .options import (
    BACKEND_DEFAULTS,
    add_backend_args,
    add_evaluator_args,
    add_json,
    add_preset,
    add_thermal_args,
    backend_env_kwargs,
    emit,
    evaluator,
    given_backend,
    thermal_overrides,
)

__all__ = ["COMMANDS", "GROUPS", "MAX_PERIODS", "MAX_SEEDS"]

# Periods of one run: the pump keeps Q and the particle positions of every fluid step (at the
# paper preset about 1 kB a step, 192 steps a period: 10,000 periods are about 2 GB), and an
# episode of 10,000 periods is days of compute; no study of the paper needs more than 24.
MAX_PERIODS = 10_000
MAX_SEEDS = 10_000  # episodes of a thermal study point: each a full run of --periods
PERIODS = Length(MAX_PERIODS, "the Q and position history of every fluid step is kept: about "
                 "2 GB at the paper preset for 10,000 periods")


def _validate_poiseuille_args(vp: argparse.ArgumentParser) -> None:
    add_json(vp)
    vp.add_argument("--march", action="store_true",
                    help="time-march to steady state instead of the steady Stokes solve")
    vp.add_argument("--N", type=int, default=8, help="duct polynomial order (default 8)")
    vp.add_argument("--N-slit", type=int, default=6, help="slit polynomial order (default 6)")
    vp.add_argument("--elements", type=int, nargs=2, default=(7, 6), metavar=("K2", "K3"),
                    help="duct elements across x2 and x3 (default 7 6)")
    vp.add_argument("--ratio", type=float, default=0.25,
                    help="geometric grading ratio toward the duct walls (default 0.25)")


def _validate_table1_args(vt: argparse.ArgumentParser) -> None:
    add_json(vt)
    vt.add_argument("--resolution", default="default", choices=["coarse", "default", "fine"],
                    help="N = 3, 4 (default, meets the tolerances) or 6 on ~1 um elements")
    vt.add_argument("--dipole", default="stresslet", choices=["none", "torque", "stresslet"],
                    help="FCM dipole terms (default: torque and stresslet iteration)")
    vt.add_argument("--t-max", type=float, default=40.0,
                    help="longest march to steady state, s (default 40)")


def _validate_thermal_args(vh: argparse.ArgumentParser) -> None:
    vh.add_argument("--quick", action="store_true", help="half the samples (about a minute)")
    vh.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    add_json(vh)


def _mesh_lobed_args(ml: argparse.ArgumentParser) -> None:
    ml.add_argument("--plot", metavar="FILE.png", help="draw elements and GLL points")
    ml.add_argument("--N", type=int, default=6, help="polynomial order (default 6)")
    ml.add_argument("--L1", type=float, default=19.0, help="channel length, um (default 19)")
    ml.add_argument("--W2", type=float, default=6.0, help="channel width x2, um (default 6)")
    ml.add_argument("--W3", type=float, default=4.0, help="channel depth x3, um (default 4)")
    ml.add_argument("--cavity", type=float, nargs=3, action="append", metavar=("XC", "YC", "R"),
                    help="a cylindrical cavity (repeatable); default two lobes of radius 3.5 "
                    "centred at x2 = +-2.25 at mid-channel")
    add_json(ml)


def _pump_peristaltic_args(pp: argparse.ArgumentParser) -> None:
    pp.add_argument("--case", default="II", help="I, II, III, IV or V (default II)")
    pp.add_argument("--periods", type=int, default=3,
                    help="drive periods; Q is averaged over all but the first (default 3; "
                         "inertial case I: at least 12, averaged after the fourth)")
    add_preset(pp)
    pp.add_argument("--hold", default="trap", choices=["trap", "penalty", "free"],
                    help="what holds the particles in x1 and x3 (default trap)")
    pp.add_argument("--dipole", default="torque", choices=["none", "torque", "stresslet"])
    pp.add_argument("--W3", type=float, help="channel width in x3, um (default 4)")
    pp.add_argument("--nu", type=float, help="kinematic viscosity, um^2/s (default: case)")
    pp.add_argument("--omega", type=float, help="drive frequency, rad/s (default: case)")
    pp.add_argument("--A", type=float, help="target amplitude, um (default 1.5)")
    pp.add_argument("--P", type=float, help="drive amplitude (default: calibrated for A)")
    add_thermal_args(pp)
    add_backend_args(pp)
    add_json(pp)


def _pump_gear_args(pg: argparse.ArgumentParser) -> None:
    pg.add_argument("--periods", type=int, default=3, help="drive periods (default 3)")
    add_thermal_args(pg)
    add_preset(pg)
    add_backend_args(pg)
    add_json(pg)


def _thermal_units_args(tu: argparse.ArgumentParser) -> None:
    tu.add_argument("--temperature", type=float, default=300.0, help="K (default 300)")
    tu.add_argument("--viscosity", type=float, default=1e-3,
                    help="dynamic viscosity, Pa s (default 1e-3, water)")
    tu.add_argument("--density", type=float, default=1000.0,
                    help="fluid density, kg/m^3 (default 1000)")
    tu.add_argument("--case", default="V", help="peristaltic case I-V (default V)")
    add_preset(tu)
    add_json(tu)


def _thermal_flux_args(tf: argparse.ArgumentParser) -> None:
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
    add_preset(tf)
    add_backend_args(tf)
    tf.add_argument("--out", help="write the result as JSON here")
    tf.add_argument("--plot", metavar="FILE.png", help="draw Q against Pe")
    add_json(tf)


def _reproduce_args(rp: argparse.ArgumentParser) -> None:
    add_preset(rp)
    rp.add_argument("--out", default="reproduce", help="output folder (default ./reproduce)")
    rp.add_argument("--vtk", action="store_true", help="also write flow fields as VTK files")
    rp.add_argument("--periods", type=int, default=4, help="periods per run (default 4)")
    rp.add_argument("--no-progress", action="store_true", help="no progress bar")


def _sweep_args(sw: argparse.ArgumentParser) -> None:
    sw.add_argument("--env", default=BASE_ID, help=f"environment id (default {BASE_ID})")
    sw.add_argument("--grid", nargs="+", required=True, metavar="NAME=v1,v2",
                    help="grid axes, e.g. nu=1,10 W3=4,8 (any pump parameter)")
    sw.add_argument("--periods", type=int, default=2, help="periods per point (default 2)")
    add_preset(sw)
    sw.add_argument("--out", default="sweep_run", help="output folder (default ./sweep_run)")
    add_evaluator_args(sw)
    add_backend_args(sw)


def cmd_validate_poiseuille(args: argparse.Namespace) -> int:
    from solvers.validation import poiseuille_report

    out = poiseuille_report(march=args.march, N_slit=args.N_slit, N=args.N,
                            elements=tuple(args.elements), ratio=args.ratio)
    if args.json:
        print_json(out)
        return 0
    for case in (out["slit"], out["duct"]):
        print(f"{case['case']:5s} N={case['N']} elements={case['elements']:3d} "
              f"unknowns/component={case['unknowns_per_component']:6d}  "
              f"max rel error {case['max_rel_error']:.3e}  "
              f"divergence {case['divergence_rel']:.1e}  ({case['seconds']:.2f} s)")
    return 0


def cmd_validate_table1(args: argparse.Namespace) -> int:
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
        print_json(out)
        return 0
    print(f"Table 1 at resolution {out['resolution']} (N={out['N']}, "
          f"{out['velocity_unknowns']} unknowns/component, {out['wall_s']:.1f} s):")
    for name in ("particle_1", "particle_2"):
        p, s = out[name], out[name]["paper_fcm"]
        print(f"  {name}: drag {p['drag']:.3f} (paper {s['drag']}, {p['drag_rel_diff']:+.2%})"
              f"  lift {p['lift']:.3f} (paper {s['lift']})  torque x3 {p['torque']:.3f} "
              f"(paper {s['torque']}, {p['torque_rel_diff']:+.2%})")
    return 0


def cmd_validate_thermal(args: argparse.Namespace) -> int:
    from solvers.thermal import thermal_report

    out = thermal_report(quick=args.quick, seed=args.seed)
    if args.json:
        print_json(out)
        return 0
    m, d, w = out["mobility_covariance"], out["periodic_diffusion"], out["wall_uniformity"]
    print(f"mobility covariance (duct): rel error {m['rel_error']:.3f} (sampling error "
          f"{m['sampling_error']:.3f}, {m['samples']} samples)")
    print(f"diffusion (periodic box): D = {d['D']:.4g} against kT M = {d['D_ref']:.4g}, "
          f"z = {d['z']:+.2f} standard errors ({d['steps']} steps)")
    print(f"wall-normal density (slit): chi-squared p = {w['p']:.3g} with the drift, "
          f"{out['wall_uniformity_p_without_drift']:.3g} without ({w['samples']} samples)")
    return 0


def cmd_thermal_units(args: argparse.Namespace) -> int:
    from micropump_env.pumps import thermal_parameters

    out = thermal_parameters(args.temperature, args.viscosity, args.density,
                             case=args.case, preset=args.preset)
    emit(out, args.json)
    return 0


def cmd_thermal_flux(args: argparse.Namespace) -> int:
    from agents.thermal_study import flux_vs_peclet, plot_flux_vs_peclet
    from solvers.io import write_atomic

    drives: dict = {"wave": None}
    for item in args.drive or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not os.path.isfile(path):
            raise ValueError(f"--drive {item!r}: must be NAME=PATH of an existing best.json")
        drives[name] = path
    if args.seeds < 1:
        raise ValueError(f"--seeds {args.seeds}: must be a positive number of episodes")
    backend = backend_env_kwargs(BASE_ID, {}, args.backend, args.device, args.dtype)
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
         *([given_backend(*(backend.get(n) for n in BACKEND_DEFAULTS))] if backend else [])])
    if args.out:
        write_atomic(args.out, json.dumps(strict_json(res), indent=1, allow_nan=False) + "\n")
    if args.plot:
        plot_flux_vs_peclet(res, args.plot, res["command"])
    if args.json:
        print_json(res, indent=1)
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
        print(one_line(f"micropump: error: {what}; the means above leave them out (more "
                        "--steps-per-period, e.g. 384, keeps noisy runs stable)"),
              file=sys.stderr)
        return 2
    return 0


def _pe_label(peclet: float | None) -> str:
    return "inf" if peclet is None else f"{peclet:g}"


def cmd_mesh_lobed(args: argparse.Namespace) -> int:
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
    emit(info, args.json)
    return 0


def cmd_pump_peristaltic(args: argparse.Namespace) -> int:
    from micropump_env.pumps import PeristalticConfig
    from micropump_env.studies import run_peristaltic

    over = {k: v for k, v in (("W3", args.W3), ("nu", args.nu), ("omega", args.omega),
                              ("A", args.A), ("P", args.P)) if v is not None}
    cfg = PeristalticConfig(case=args.case, preset=args.preset, hold=args.hold,
                            dipole=args.dipole, **over, **thermal_overrides(args))
    backend = backend_env_kwargs(BASE_ID, {}, args.backend, args.device, args.dtype)
    _, out = run_peristaltic(cfg, args.periods, seed=args.seed, **backend)
    out.pop("seconds")
    emit(out, args.json)
    return 0


def cmd_pump_gear(args: argparse.Namespace) -> int:
    from micropump_env.studies import run_gear

    backend = backend_env_kwargs(GEAR_ID, {}, args.backend, args.device, args.dtype)
    _, out = run_gear(args.preset, args.periods, seed=args.seed, **thermal_overrides(args),
                      **backend)
    for k in ("seconds", "period_means"):
        out.pop(k)
    emit(out, args.json)
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from micropump_env.studies import reproduce

    res = reproduce(args.preset, args.out, vtk=args.vtk, progress=not args.no_progress,
                    periods=args.periods)
    print_json({"report": f"{args.out}/report.md", "table2": {
        r["case"]: r["Q_over_a3omega"] for r in res["table2"]},
        "gear_Q_over_a3omega": res["gear"]["Q_over_a3omega"]})
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from agents.sweep import check_grid, parse_grid, point_label, run_sweep

    grid = parse_grid(args.grid)
    check_grid(args.env, grid)
    base = backend_env_kwargs(args.env, {"preset": args.preset}, args.backend, args.device,
                               args.dtype)
    ev = evaluator(args)
    try:
        # in this process: the CSV grows point by point; in parallel: a batch per round of workers
        rows = run_sweep(args.env, grid, args.out, ev, periods=args.periods,
                         base_kwargs=base,
                         batch=args.workers if args.evaluator in ("pool", "dask") else 1)
    finally:
        ev.close()
    plot = os.path.join(args.out, "sweep.png")
    print_json({"csv": os.path.join(args.out, "sweep.csv"),
                "plot": plot if os.path.exists(plot) else None, "rows": rows})
    failed = [r for r in rows if not r["ok"]]
    if failed:
        names = list(grid)
        print(f"micropump: error: {len(failed)} of {len(rows)} sweep points failed: "
              + "; ".join(f"{point_label(r, names)} ({r['error']})" for r in failed)
              + f"; every point is in {args.out}/sweep.csv", file=sys.stderr)
        return 2
    return 0


GROUPS = {("validate",): "verification runs against exact solutions",
          ("mesh",): "build and draw meshes",
          ("pump",): "run a pump with the paper's drive",
          ("thermal",): "thermal noise: physical units, flux against the Peclet number"}

COMMANDS = (
    Command(("validate", "poiseuille"), "slit and 6 x 4 duct Poiseuille flow: max relative "
            "error against the exact (series) solution", _validate_poiseuille_args,
            cmd_validate_poiseuille),
    Command(("validate", "table1"), "the paper's Table 1: two particles held fixed in a "
            "pressure-driven channel; restoring forces and torques vs the paper",
            _validate_table1_args, cmd_validate_table1),
    Command(("validate", "thermal"), "thermal noise: velocity covariance against the FCM "
            "mobility (duct), diffusion in a periodic box, wall-normal density between walls "
            "with and without the Ito drift", _validate_thermal_args, cmd_validate_thermal),
    Command(("mesh", "lobed"), "the gear pump's lobed channel (curved elements)",
            _mesh_lobed_args, cmd_mesh_lobed, files=("plot",)),
    Command(("pump", "peristaltic"), "the peristaltic pump (the paper's Table 2)",
            _pump_peristaltic_args, cmd_pump_peristaltic, lengths={"periods": PERIODS}),
    Command(("pump", "gear"), "the gear pump (the paper's Figure 9)", _pump_gear_args,
            cmd_pump_gear, lengths={"periods": PERIODS}),
    Command(("thermal", "units"), "kT in the solver's units and the Peclet number of a "
            "peristaltic case for a physical temperature, viscosity and density",
            _thermal_units_args, cmd_thermal_units),
    Command(("thermal", "flux"), "net flux Q/(a^3 omega) of the paper's wave (and CMA-ES "
            "drives) against the Peclet number, with confidence intervals from independent "
            "seeds", _thermal_flux_args, cmd_thermal_flux, files=("out", "plot"),
            parameters={"peclets": "peclet"},
            lengths={"periods": PERIODS, "seeds": Length(MAX_SEEDS, "each seed a full run")}),
    Command(("reproduce",), "run the paper's pump studies (Table 2, Figures 5, 7, 9) and "
            "write a Markdown report with figures", _reproduce_args, cmd_reproduce,
            folder=RunFolder("reproduce", what="report"), lengths={"periods": PERIODS}),
    Command(("sweep",), "parameter study with the paper's drive (CSV + plot)", _sweep_args,
            cmd_sweep, folder=RunFolder("sweep", what="sweep"), lengths={"periods": PERIODS},
            env="env"),
)
