"""Draw the learning curves of `micropump train` runs (seeds of one setting) beside the returns
of the paper's drive and of a CMA-ES drive on the first run's evaluation episode.

    python examples/rl_learning_curve.py RUN_DIR [RUN_DIR ...] --out OUT.png [--drive BEST.json]

(``OUT.png`` as the last positional argument, without ``--out``, is the older form the
captions of the shipped figures show.)
"""

import argparse
import json
import os

from agents.report import learning_curve
from agents.rl import baseline_return, drive_returns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", metavar="RUN_DIR",
                    help="run folders of micropump train (then OUT.png, without --out)")
    ap.add_argument("--out", metavar="OUT.png",
                    help="the figure to write (default: the last positional argument)")
    ap.add_argument("--drive", help="a CMA-ES best.json (K = 3 wave space)")
    ap.add_argument("--title", default="")
    args = ap.parse_args()
    if args.out:
        runs, out = args.paths, args.out
    elif len(args.paths) < 2:
        ap.error("need at least one run folder and the output figure (--out OUT.png)")
    else:
        runs, out = args.paths[:-1], args.paths[-1]
    with open(os.path.join(runs[0], "meta.json")) as f:
        meta = json.load(f)
    seed = meta["seed"] + 1000  # the evaluation env's seed (agents.rl)
    ref = {"paper's drive": baseline_return(meta["env_id"], meta["env_kwargs"], seed)}
    if args.drive:
        ref["CMA-ES drive"] = drive_returns(meta["env_id"], meta["env_kwargs"], args.drive,
                                            [seed])[0]
    cmd = "python examples/rl_learning_curve.py " + " ".join(
        runs + (["--out", out] if args.out else [out])
        + (["--drive", args.drive] if args.drive else [])
        + ([f"--title {json.dumps(args.title)}"] if args.title else []))
    print(json.dumps({"figure": learning_curve(runs, out, ref, cmd, args.title), **ref}))


if __name__ == "__main__":
    main()
