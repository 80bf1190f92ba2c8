"""The drive searches: ``optimize cmaes`` (CMA-ES), ``optimize gradient`` (L-BFGS-B with the
exact gradient) and ``optimize open-loop`` (free actions of one episode)."""

from __future__ import annotations

import argparse
import sys

from .contract import Command, Length, RunFolder, print_json
from .learn import ratio_text
from .options import (
    AUTO_SPACES,
    CHECKPOINT_HELP,
    RESTART_MODES,
    add_backend_args,
    add_env_args,
    add_evaluator_args,
    add_preset,
    backend_env_kwargs,
    evaluator,
    start_drive,
    torch_backend,
)

__all__ = ["COMMANDS", "GROUPS", "MAX_BUDGET"]

# Evaluations of one search: the log keeps each one's parameters and result (about 1 kB), and
# each is at least a simulated episode; 10**6 is far past any study here (400 at most).
MAX_BUDGET = 1_000_000
BUDGET = Length(MAX_BUDGET, "each evaluation a simulated episode, its record kept in the log")
PERIODS = Length(1_000, "periods of one evaluation; a gradient keeps the graph of all of them "
                 "without --checkpoint")


def _cmaes_args(oc: argparse.ArgumentParser) -> None:
    add_env_args(oc, '{"case": "II", "peclet": 30}')
    oc.add_argument("--x0", metavar="BEST.json", help="start the search at an earlier run's "
                    "reported drive (default: the paper's drive)")
    oc.add_argument("--budget", type=int, default=64, help="evaluations (default 64)")
    oc.add_argument("--K", type=int, default=1, help="harmonics per particle (default 1)")
    oc.add_argument("--periods", type=int, default=2, help="periods per evaluation (default 2)")
    oc.add_argument("--sigma0", type=float, default=1.0,
                    help="initial step size, a multiple of the per-parameter scales (default 1)")
    oc.add_argument("--popsize", type=int, help="population size (default pycma's)")
    oc.add_argument("--restarts", type=int, default=0, help="restarts (default 0)")
    oc.add_argument("--restart-mode", default="ipop", choices=RESTART_MODES,
                    help="IPOP (population doubled) or BIPOP (alternating with small "
                         "populations) restarts (default ipop)")
    oc.add_argument("--space", default="auto", choices=AUTO_SPACES,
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
    add_preset(oc, default=None)
    oc.add_argument("--seed", type=int, default=1, help="random seed of the search (default 1)")
    oc.add_argument("--out", default="cmaes_run", help="output folder (default ./cmaes_run)")
    oc.add_argument("--resume", action="store_true", help="continue the run in --out")
    oc.add_argument("--json", action="store_true",
                    help="print the result as a JSON object (default: a readable summary)")
    add_evaluator_args(oc)
    add_backend_args(oc)


def _gradient_args(og: argparse.ArgumentParser) -> None:
    add_env_args(og, '{"case": "V"}')
    og.add_argument("--x0", metavar="BEST.json", help="start at an earlier run's reported "
                    "drive (default: the paper's drive)")
    og.add_argument("--budget", type=int, default=32,
                    help="evaluations, each an episode and its gradient (default 32)")
    og.add_argument("--K", type=int, default=3, help="harmonics (default 3)")
    og.add_argument("--periods", type=int, default=2, help="periods per evaluation (default 2)")
    og.add_argument("--space", default="auto", choices=AUTO_SPACES,
                    help="search space, as for optimize cmaes (default auto: wave for the "
                         "peristaltic pump)")
    add_preset(og, default=None)
    og.add_argument("--seed", type=int, default=1,
                    help="seed of the start jitter of every evaluation (default 1)")
    add_backend_args(og, gradient=True)
    og.add_argument("--checkpoint", action="store_true", help=CHECKPOINT_HELP)
    og.add_argument("--out", default="gradient_run", help="output folder (default "
                    "./gradient_run)")
    og.add_argument("--json", action="store_true",
                    help="print the result as a JSON object (default: a readable summary)")


def _open_loop_args(ol: argparse.ArgumentParser) -> None:
    add_env_args(ol, '{"case": "V"}')
    ol.add_argument("--intervals", type=int, default=64,
                    help="control intervals of the episode (default 64, the horizon)")
    ol.add_argument("--budget", type=int, default=20,
                    help="evaluations, each an episode and its gradient (default 20)")
    ol.add_argument("--initial", default="wave", metavar="wave|zero|BEST.json",
                    help="initial actions: the paper's wave, zero, or the drive of a best.json "
                         "of optimize cmaes/gradient (default wave)")
    ol.add_argument("--seed", type=int, default=0, help="reset seed of the episode (default 0)")
    add_backend_args(ol, gradient=True)
    ol.add_argument("--checkpoint", action="store_true", help=CHECKPOINT_HELP)
    ol.add_argument("--out", default="open_loop_run", help="output folder (default "
                    "./open_loop_run)")
    ol.add_argument("--json", action="store_true",
                    help="print the result as a JSON object (default: a readable summary)")


def cmd_optimize_cmaes(args: argparse.Namespace) -> int:
    from agents.drive_search import search_drive

    env_kwargs = backend_env_kwargs(args.env, args.env_kwargs, args.backend, args.device,
                                     args.dtype)
    ev = evaluator(args)
    try:
        out = search_drive(args.env, args.out, ev, budget=args.budget, K=args.K,
                           periods=args.periods, preset=args.preset, space=args.space,
                           sigma0=args.sigma0, popsize=args.popsize, restarts=args.restarts,
                           restart_mode=args.restart_mode, power_budget=args.power_budget,
                           noise=args.noise, scales=not args.no_scales, seed=args.seed,
                           env_kwargs=env_kwargs, start=start_drive(args.x0),
                           resume=args.resume,
                           progress=not args.json and sys.stderr.isatty())
    finally:
        ev.close()
    if args.json:
        print_json(out)
    else:
        print(f"{_best_drive(out)}, mean power "
              f"{out['best_mean_power_over_baseline']:.3g} x, {out['evaluations']} evaluations, "
              f"{out['restarts_used']} restarts\nparameters: {out['best_params']}\nplots: "
              f"{out['convergence_plot']}, {out['Q_plot']}")
    return 0


def _best_drive(out: dict) -> str:
    """The best drive of a search (``optimize cmaes`` or ``gradient``) against the paper's."""
    ratio = ratio_text(out["best_over_baseline"], out.get("best_improvement_over_abs_baseline"))
    return (f"best drive: {ratio} the paper's drive (Q/(a^3 omega) "
            f"{out['best_Q_over_a3omega']:.4f} against {out['baseline_Q_over_a3omega']:.4f})")


def cmd_optimize_gradient(args: argparse.Namespace) -> int:
    from agents.gradient_search import search_gradient

    env_kwargs, device, dtype = torch_backend(args, "the gradient search")
    out = search_gradient(args.env, args.out, budget=args.budget, K=args.K,
                          periods=args.periods, preset=args.preset, space=args.space,
                          seed=args.seed, env_kwargs=env_kwargs, device=device, dtype=dtype,
                          start=start_drive(args.x0), checkpoint=args.checkpoint,
                          progress=not args.json and sys.stderr.isatty())
    if args.json:
        print_json(out)
    else:
        print(f"{_best_drive(out)}, {out['evaluations']} evaluations "
              f"(episode + gradient), {out['wall_s']:.0f} s\nparameters: {out['best_params']}")
    return 0


def cmd_optimize_open_loop(args: argparse.Namespace) -> int:
    from agents.open_loop import optimize_open_loop

    env_kwargs, device, dtype = torch_backend(args, "open-loop control")
    out = optimize_open_loop(args.out, env_id=args.env, env_kwargs=env_kwargs,
                             intervals=args.intervals, budget=args.budget, seed=args.seed,
                             initial=args.initial, device=device, dtype=dtype,
                             checkpoint=args.checkpoint,
                             progress=not args.json and sys.stderr.isatty())
    if args.json:
        print_json(out)
    else:
        ratio = ratio_text(out["over_baseline"], out.get("improvement_over_abs_baseline"))
        print(f"open-loop actions: return {out['return']:.4f} = {ratio} "
              f"the paper's wave ({out['baseline_return']:.4f}), {out['evaluations']} "
              f"evaluations, {out['wall_s']:.0f} s\nactions: {args.out}/actions.json, "
              f"figure: {out['figure']}")
    return 0


GROUPS = {("optimize",): "search drives that pump more than the baseline"}

COMMANDS = (
    Command(("optimize", "cmaes"), "CMA-ES over Fourier waveforms and phases", _cmaes_args,
            cmd_optimize_cmaes, env="env", lengths={"budget": BUDGET, "periods": PERIODS},
            parameters={"start": "x0"},
            folder=RunFolder("cmaes", resume="resume", what="CMA-ES run",
                             hint="use --resume to continue it or another --out")),
    Command(("optimize", "gradient"), "L-BFGS-B with the exact gradient through the "
            "simulator (torch backend; the CMA-ES drive space and objective)",
            _gradient_args, cmd_optimize_gradient, env="env", parameters={"start": "x0"},
            lengths={"budget": BUDGET, "periods": PERIODS},
            folder=RunFolder("gradient", held_by_library=False, what="gradient search",
                             manifest=("log.json", "best.json"))),
    Command(("optimize", "open-loop"), "a free action per particle per control interval of "
            "one episode, by L-BFGS-B with the exact gradient (torch backend)",
            _open_loop_args, cmd_optimize_open_loop, env="env",
            lengths={"budget": BUDGET},
            folder=RunFolder("open-loop", held_by_library=False, what="open-loop search",
                             manifest=("log.json", "actions.json", "actions.png"))),
)
