"""Train an MLP policy through the simulator (analytic policy gradient, ``agents.apg``) on
case V, or load a trained one, and play one deterministic episode of the ordinary numpy env
beside the paper's drive.

    python examples/apg_case_v.py --out results/apg/RUN --steps 4096   # train, then play
    python examples/apg_case_v.py --play results/apg/RUN [--seed 123]  # play a trained run
"""

from __future__ import annotations

import argparse
import json

import gymnasium as gym

import micropump_env  # noqa: F401  (registers the environments)
from agents.apg import load_apg_policy, train_apg
from agents.baselines import baseline_policy, rollout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="train into this new run folder")
    ap.add_argument("--play", metavar="FOLDER", help="play the policy of this run folder")
    ap.add_argument("--steps", type=int, default=4096, help="training env steps")
    ap.add_argument("--num-envs", type=int, default=2, help="pumps in the batch")
    ap.add_argument("--horizon", type=int, default=16, help="intervals per update")
    ap.add_argument("--episode-steps", type=int, help="intervals per episode (default 64)")
    ap.add_argument("--seed", type=int, default=123, help="the played episode's reset seed")
    args = ap.parse_args()
    if (args.out is None) == (args.play is None):
        ap.error("give --out (train) or --play (a trained run)")
    folder = args.play
    summary = None
    if args.out is not None:
        summary = train_apg(args.out, env_kwargs={"case": "V"}, num_envs=args.num_envs,
                            horizon=args.horizon, steps=args.steps,
                            episode_steps=args.episode_steps, progress=False)
        folder = args.out
    actor = load_apg_policy(folder)  # numpy obs -> numpy action
    kwargs = dict(actor.env_kwargs)
    if actor.record.get("episode_steps") not in (None, micropump_env.MAX_EPISODE_STEPS):
        kwargs["max_episode_steps"] = int(actor.record["episode_steps"])
    env = gym.make(actor.env_id, **kwargs)
    total = rollout(env, actor, 10**9, seed=args.seed)["return"]
    paper = rollout(env, baseline_policy(env), 10**9, seed=args.seed)["return"]
    env.close()
    out = {"return": total, "paper_drive_return": paper, "over_paper_drive": total / paper}
    if summary is not None:
        out.update({"steps_done": summary["steps_done"], "wall_s": summary["wall_s"],
                    "reached": summary["reached"]})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
