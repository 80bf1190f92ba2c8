"""Learning agents: ``train ppo|sac`` (stable-baselines3 or Ray RLlib), ``train apg``
(gradients through the simulator), ``evaluate`` and ``leaderboard``."""

from __future__ import annotations

import argparse
import glob
import os
import sys

from ..registration import BASE_ID
from .contract import Command, Length, RunFolder, print_json
from .options import (
    ARRAY_BACKENDS,
    BACKEND_DEFAULTS,
    DTYPES,
    RL_LIBRARIES,
    VEC_ENVS,
    add_backend_args,
    add_json,
    add_preset,
    backend_env_kwargs,
    check_backend,
    json_object,
)

__all__ = ["COMMANDS", "GROUPS", "MAX_EPISODES", "TRAIN_BACKENDS", "evaluate_env_kwargs",
           "ratio_text", "train_recorded"]

TRAIN_BACKENDS = ("numpy", "torch", *RL_LIBRARIES)  # sb3, rllib: deprecated, for --library
MAX_EPISODES = 10_000  # episodes of one evaluation: each a full simulated episode
EPISODES = Length(MAX_EPISODES, "each episode a full simulation of the horizon")
# environment steps of one training: SB3 keeps a record per step in its buffers, and 10**9
# steps at the measured 200-1000 steps/s on this kind of machine are weeks
STEPS = Length(100_000_000, "weeks of simulation at the measured 200-1000 steps/s")
# control intervals of one APG episode: the pump keeps Q of every fluid step, and the BPTT
# window (--horizon) keeps its graph; 10**6 intervals (62,500 drive periods) is days
EPISODE_STEPS = Length(1_000_000, "each interval a simulated control step whose Q is kept")
HORIZON = Length(4_096, "the graph of every interval of the window is held for the backward "
                 "pass: about 30 MB an interval for one pump of case II")
N_EVAL = Length(MAX_EPISODES, "each a full simulated episode")


def _train_args(tr: argparse.ArgumentParser) -> None:
    tr.add_argument("--env", default=BASE_ID, help=f"environment id (default {BASE_ID})")
    tr.add_argument("--steps", type=int, help="environment steps (default: the "
                    "hyperparameter file's n_timesteps, else 4096; with --resume the new total)")
    tr.add_argument("--n-envs", type=int, help="parallel environments (default: the "
                    "hyperparameter file's n_envs, else 2)")
    tr.add_argument("--case", help="peristaltic case I-V (default: the env's, II)")
    tr.add_argument("--env-kwargs", type=json_object, default={}, metavar="JSON",
                    help='further environment arguments, e.g. \'{"peclet": 30}\'')
    tr.add_argument("--hyperparams", metavar="FILE", help="RL Baselines3 Zoo YAML file (the "
                    "entry of --env), or 'default' for the project's "
                    "(agents/hyperparams/ALGO.yml)")
    tr.add_argument("--resume", metavar="DIR", help="continue the training in DIR from its "
                    "latest checkpoint (normalization statistics and SAC replay buffer "
                    "included; the other options are those of the run)")
    tr.add_argument("--vec-env", default="batched", choices=VEC_ENVS,
                    help="how the environments run: batched (default: all pumps stepped in "
                         "lockstep in this process), subproc (one process each) or dummy")
    tr.add_argument("--library", choices=RL_LIBRARIES,
                    help="the RL library: sb3 (default: stable-baselines3 in this process) or "
                    "rllib (Ray RLlib PPO: a local Ray instance, or a cluster with --address)")
    tr.add_argument("--backend", choices=TRAIN_BACKENDS, action="append",
                    help="the simulator's array backend: numpy (default) or torch (with sb3; "
                    "the numpy numbers to round-off, on a CPU or CUDA device: "
                    "docs/gradients.md); sb3 and rllib here are deprecated spellings of "
                    "--library")
    add_backend_args(tr, backend=False)
    tr.add_argument("--address", help="with --library rllib: 'auto' or HOST:PORT of a running "
                    "Ray cluster (default: start a local instance)")
    tr.add_argument("--env-runners", type=int, default=0, help="with --library rllib: Ray "
                    "env-runner actors, each stepping --n-envs batched pumps (default 0: "
                    "sample in the driver)")
    tr.add_argument("--residual", metavar="BEST.json", help="residual policy: the actions "
                    "are corrections to this CMA-ES drive (K = 3 travelling-wave space), the "
                    "total clipped to the force bound (agents/residual.py)")
    tr.add_argument("--residual-scale", type=float, default=1.0, help="force of a policy "
                    "action of 1 with --residual, in units of the force bound (default 1)")
    add_preset(tr, default=None)
    tr.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    tr.add_argument("--out", default="rl_run", help="output folder (default ./rl_run)")
    tr.add_argument("--json", action="store_true", help="quiet training, JSON summary")


def train_recorded(path: str) -> dict:
    """The options a training in ``path`` recorded in its ``meta.json`` (JSON only), keyed by
    the options of ``train``: what options given with ``--resume`` must equal."""
    from solvers.io import read_json

    meta = read_json(os.path.join(path, "meta.json"))
    if not isinstance(meta, dict):
        raise ValueError(f"{path}/meta.json: not a training record (an object)")
    kw = meta.get("env_kwargs") if isinstance(meta.get("env_kwargs"), dict) else {}
    rec = {"env": meta.get("env_id"), "seed": meta.get("seed"), "n_envs": meta.get("n_envs"),
           "library": "rllib" if meta.get("backend") == "rllib" else "sb3",
           "algo": "ppo" if meta.get("backend") == "rllib" else meta.get("algo"),
           "env_kwargs": kw, "case": kw.get("case"), "preset": kw.get("preset"),
           "device": kw.get("device"), "dtype": kw.get("dtype")}
    if meta.get("backend") != "rllib":
        rec["vec_env"] = meta.get("vec_env")
    else:
        rec["env_runners"] = meta.get("num_env_runners")
    return {k: v for k, v in rec.items() if v is not None}


def _evaluate_args(ev: argparse.ArgumentParser) -> None:
    ev.add_argument("model", help="folder written by `micropump train` (or its model.zip)")
    ev.add_argument("--episodes", type=int, default=1, help="episodes (default 1)")
    ev.add_argument("--seed", type=int, default=123, help="episode k is reset with seed + k "
                    "(default 123)")
    ev.add_argument("--env-kwargs", type=json_object, default=None, metavar="JSON",
                    help="change the training configuration, e.g. '{\"case\": \"V\"}'")
    ev.add_argument("--drive", metavar="BEST.json", help="also play this CMA-ES drive (in the "
                    "search space its best.json records, else K = 3 travelling wave) on the "
                    "same episodes")
    ev.add_argument("--backend", choices=ARRAY_BACKENDS,
                    help="array backend of the simulator for these episodes: numpy or torch "
                         "(default: the training's); a device or dtype not given with it is "
                         "the default's (cpu, float64)")
    ev.add_argument("--device", metavar="DEVICE", help="torch device of the simulator "
                    "(cpu, cuda, cuda:1, ...; default: the training's)")
    ev.add_argument("--dtype", choices=DTYPES, help="floating point of the simulator: "
                    "float64 or float32 (torch only; default: the training's)")
    add_json(ev)


def _leaderboard_args(lb: argparse.ArgumentParser) -> None:
    lb.add_argument("runs", nargs="+", metavar="RUN", help="run folders: of `micropump train` "
                    "(SB3, RLlib, APG) or of any code in the layout of docs/leaderboard.md "
                    "(any SB3 or sb3-contrib algorithm, a plain callable; glob patterns are "
                    "expanded)")
    lb.add_argument("--out", required=True, help="folder for leaderboard.json, leaderboard.md "
                    "and the evaluations (reused while the episodes, model and drive are "
                    "unchanged)")
    lb.add_argument("--callable", action="append", default=[], dest="callables",
                    metavar="MODULE:FUNCTION", help="allow runs whose meta.json names this "
                    "installed policy factory to be scored (repeatable; code a folder names is "
                    "imported only when named here, and never from a handed-in folder, beside "
                    "one or from the current directory; agents.submissions:mlp_policy needs "
                    "no --callable)")
    lb.add_argument("--page", help="also put the table between the leaderboard markers of "
                    "this Markdown page (a file holding both markers, checked before any run "
                    "is played) and draw its figures (aggregate, performance profiles, "
                    "learning curves) into figures/ beside it (leaderboard_*.png)")
    lb.add_argument("--variants", action="store_true", help="also the reference returns of "
                    "every registered id on its held-out episodes (OUT/references.json, what "
                    "`python docs/_scripts/gen_task_pages.py --references` puts on the task pages)")
    add_json(lb)


def _train_library(args: argparse.Namespace) -> tuple[str, str | None]:
    """The RL library (``--library``, default sb3) and the simulator's array backend
    (``--backend``; None: not given) of ``train``. ``--backend sb3|rllib`` is the deprecated
    spelling of ``--library``: taken, with a warning."""
    values = list(args.backend or [])
    old = [v for v in values if v in RL_LIBRARIES]
    array = [v for v in values if v not in RL_LIBRARIES]
    if old:
        print(f"micropump: warning: --backend {old[0]} is deprecated: give --library {old[0]} "
              "(--backend names the simulator's array backend, numpy or torch)",
              file=sys.stderr)
    library = [*([args.library] if args.library else []), *old]
    for kind, flag in ((library, "--library"), (array, "--backend")):
        if len(set(kind)) > 1:
            raise ValueError(f"{flag} {' and '.join(kind)}: give one")
    return (library[0] if library else "sb3"), (array[0] if array else None)


def cmd_train(args: argparse.Namespace) -> int:
    from agents.rl import train

    verbose = 0 if args.json else 1
    library, array = _train_library(args)
    if library == "rllib" and args.algo != "ppo":
        raise ValueError(f"--library rllib: trains ppo only (got {args.algo})")
    if args.resume is not None:
        from agents.rllib import is_rllib_folder

        if is_rllib_folder(args.resume):
            from agents.rllib import resume_rllib

            meta = resume_rllib(args.resume, steps=args.steps, address=args.address,
                                progress=not args.json)
            print_json({**meta, "model": f"{args.resume}/checkpoint"})
            return 0
        from agents.rl import resume

        meta = resume(args.resume, steps=args.steps, verbose=verbose)
        print_json({**meta, "model": f"{args.resume}/model.zip"})
        return 0
    if library == "sb3" and (args.address is not None or args.env_runners):
        raise ValueError("--address and --env-runners: with --library rllib only")
    hp = None
    if args.hyperparams is not None:
        from agents.hyperparams import default_file, load_hyperparams

        path = default_file(args.algo) if args.hyperparams == "default" else args.hyperparams
        hp = load_hyperparams(path, args.env)
    from agents.evaluators import DEFAULT_PRESET, check_env_kwargs, check_preset, one_value

    env_kwargs = check_env_kwargs(args.env, args.env_kwargs)
    env_kwargs["preset"] = check_preset(one_value(env_kwargs, "preset", args.preset,
                                                  DEFAULT_PRESET, "preset"))
    case = one_value(env_kwargs, "case", args.case, None, "case")
    if case is not None:
        env_kwargs["case"] = case
    env_kwargs = backend_env_kwargs(args.env, env_kwargs, array, args.device, args.dtype)
    if library == "rllib":
        if env_kwargs.get("backend", "numpy") != "numpy":
            raise ValueError("--library rllib and --backend torch: RLlib training steps its "
                             "env runners on the numpy simulator only; train on torch with "
                             "stable-baselines3 (leave out --library rllib)")
        return _train_rllib(args, env_kwargs, hp)
    residual = None
    if args.residual is not None:
        from agents.residual import drive_spec

        residual = drive_spec(args.residual, args.env, env_kwargs, scale=args.residual_scale)
    meta = train(args.algo, args.env, args.steps, args.out, n_envs=args.n_envs,
                 vec_env=args.vec_env, seed=args.seed, env_kwargs=env_kwargs,
                 verbose=verbose, hyperparams=hp, residual=residual)
    print_json({**meta, "model": f"{args.out}/model.zip"})
    return 0


def _train_rllib(args: argparse.Namespace, env_kwargs: dict, hp: dict | None) -> int:
    from agents.rl import DEFAULT_N_ENVS, DEFAULT_STEPS
    from agents.rllib import train_rllib

    if args.residual is not None:
        raise ValueError("--residual: with --library sb3 only")
    hp = hp or {}
    steps = args.steps or hp.get("n_timesteps") or DEFAULT_STEPS
    n_envs = args.n_envs or hp.get("n_envs") or DEFAULT_N_ENVS
    meta = train_rllib(args.env, steps, args.out, n_envs, seed=args.seed,
                       env_kwargs={**hp.get("env_kwargs", {}), **env_kwargs},
                       address=args.address, num_env_runners=args.env_runners,
                       hyperparams=hp or None, progress=not args.json)
    print_json({**meta, "model": f"{args.out}/checkpoint"})
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from agents.rllib import is_rllib_folder

    if os.path.isdir(args.model) and is_rllib_folder(args.model):
        from agents.rllib import evaluate_rllib as evaluate
    else:
        from agents.rl import evaluate
    res = evaluate(args.model, args.episodes, seed=args.seed,
                   env_kwargs=evaluate_env_kwargs(args), drive=args.drive)
    if args.json:
        print_json(res)
        return 0
    line = (f"mean return {res['mean_return']:.4f} +- {res['std_return']:.4f} over "
            f"{res['episodes']} episodes: "
            f"{ratio_text(res['over_baseline'], res.get('improvement_over_abs_baseline'))} "
            f"the paper's drive ({res['baseline_return']:.4f} on the same episodes)")
    if "cmaes_return" in res:
        line += (f", {ratio_text(res['over_cmaes'], res.get('improvement_over_abs_cmaes'))} "
                 f"the CMA-ES drive ({res['cmaes_return']:.4f})")
    print(line)
    return 0


def ratio_text(ratio, improvement) -> str:
    """A return against a reference's, in words: ``1.234 x`` where the reference is positive
    (``agents.ratios.over_baseline``), else the improvement over its magnitude."""
    if ratio is not None:
        return f"{ratio:.3f} x"
    if improvement is not None:
        return f"{improvement:+.1%} of |return| over"
    return "undefined against"


def evaluate_env_kwargs(args: argparse.Namespace):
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
        check_backend(kw)
    return kw


def cmd_leaderboard(args: argparse.Namespace) -> int:
    from agents.leaderboard import build, markdown, replace_table

    variants = None
    if args.variants:
        from agents.evaluators import env_ids

        variants = env_ids()
    runs = [r for pattern in args.runs for r in sorted(glob.glob(pattern)) or [pattern]]
    if args.page:  # the page and its figures: refused before the work if not usable
        from agents.leaderboard import check_page
        from agents.leaderboard_figures import FIGURES
        from solvers.io import check_output_file

        check_page(args.page)  # a regular file (not a link) with the markers
        for name in FIGURES:
            check_output_file(os.path.join(os.path.dirname(args.page), "figures", name),
                              "page (its figures/)")
    table = build(runs, args.out, progress=not args.json, variants=variants,
                  callables=args.callables)
    figures = []
    if args.page:
        from agents.leaderboard_figures import write_figures

        replace_table(args.page, markdown(table))
        figures = write_figures(table, os.path.join(os.path.dirname(args.page), "figures"))
    if args.json:
        print_json(table)
        return 0
    for s in table["skipped"]:  # each run that is not on the table, with the reason
        print(f"not on the table: {s['run']}: {s['why']}", file=sys.stderr)
    n = sum(len(t["entries"]) for t in table["tasks"].values())
    print(f"{n} entries over {len(table['tasks'])} tasks ({len(table['skipped'])} runs not on "
          f"the table): {args.out}/leaderboard.md" + (f", {args.page}" if args.page else "")
          + (f"; figures: {', '.join(figures)}" if figures else ""))
    return 0


def cmd_train_apg(args: argparse.Namespace) -> int:
    from agents import apg

    out = apg.run_from_args(args)
    if args.json:
        print_json(out)
    else:
        final = out.get("final_eval") or {}
        reached = out.get("reached")
        ratio = ratio_text(final.get("over_baseline"),
                           final.get("improvement_over_abs_baseline"))
        print(f"APG: {out['steps_done']} env steps in {out['wall_s']:.0f} s; final {ratio} "
              "the paper's drive"
              + (f"; {reached['target']:g}x first at {reached['env_steps']} steps "
                 f"({reached['wall_s']:.0f} s)" if reached else "") + f"\nrun: {args.out}")
    return 0


def _old_leaderboard(folder: str) -> bool:
    from agents.leaderboard import is_leaderboard_folder

    return is_leaderboard_folder(folder)


def _apg_recorded(path: str) -> dict:
    from agents.apg import recorded_options

    return recorded_options(path)


def _apg_args(p: argparse.ArgumentParser) -> None:
    from agents import apg

    apg.add_arguments(p)


GROUPS = {("train",): "train an agent: ppo or sac (stable-baselines3 or Ray RLlib; the rl "
                      "extra), or apg (an MLP policy trained by gradients through the "
                      "simulator)"}

_TRAINING = RunFolder("sb3", kinds=("rllib",), resume="resume", resume_is_folder=True,
                      what="training", recorded=train_recorded,
                      resume_takes=frozenset({"steps", "address"}),
                      hint="continue it with --resume, or choose another --out")

COMMANDS = (
    *(Command(("train", algo), f"train {algo.upper()} (stable-baselines3, or RLlib with "
              "--library rllib)", _train_args, cmd_train, folder=_TRAINING, env="env",
              fixed={"algo": algo}, lengths={"steps": STEPS},
              parameters={"num_env_runners": "env_runners"}) for algo in ("ppo", "sac")),
    Command(("train", "apg"), "train an MLP policy by backpropagation through the simulator "
            "(analytic policy gradient over a few control intervals; the torch backend; "
            "docs/gradients.md)", _apg_args, cmd_train_apg, env="env",
            lengths={"steps": STEPS, "episode_steps": EPISODE_STEPS, "horizon": HORIZON,
                     "n_eval": N_EVAL},
            lazy=True,
            folder=RunFolder("apg", resume="resume", what="APG training",
                             recorded=_apg_recorded, resume_takes=frozenset({"steps"}),
                             hint="continue it with --resume, or choose another --out")),
    Command(("evaluate",), "evaluate a trained model against the baseline", _evaluate_args,
            cmd_evaluate, lengths={"episodes": EPISODES}),
    Command(("leaderboard",), "score training folders on the leaderboard's held-out "
            "episodes and write the table (docs/leaderboard.md)", _leaderboard_args,
            cmd_leaderboard, files=("page",),
            folder=RunFolder("leaderboard", what="leaderboard", adopt=_old_leaderboard)),
)
