"""Draw the learning curve of a `micropump train` run beside the returns of the paper's drive
and of a CMA-ES drive on the evaluation episodes.

    python examples/rl_learning_curve.py RUN_DIR OUT.png [--drive BEST.json]
"""

import argparse
import json
import os

from agents.report import learning_curve
from agents.rl import baseline_return, drive_returns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("out")
    ap.add_argument("--drive", help="a CMA-ES best.json (K = 3 wave space)")
    args = ap.parse_args()
    with open(os.path.join(args.run, "meta.json")) as f:
        meta = json.load(f)
    seed = meta["seed"] + 1000  # the evaluation env's seed (agents.rl)
    ref = {"paper's drive": baseline_return(meta["env_id"], meta["env_kwargs"], seed)}
    if args.drive:
        ref["CMA-ES drive"] = drive_returns(meta["env_id"], meta["env_kwargs"], args.drive,
                                            [seed])[0]
    cmd = "python examples/rl_learning_curve.py " + " ".join(
        [args.run, args.out] + (["--drive", args.drive] if args.drive else []))
    print(json.dumps({"figure": learning_curve(args.run, args.out, ref, cmd), **ref}))


if __name__ == "__main__":
    main()
