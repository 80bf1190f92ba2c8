"""The paper's Table 1 and Figures 2-3: two particles held fixed in a pressure-driven channel.

    python examples/table1.py [--resolution coarse|default|fine] [--out DIR] [--figures DIR]

Writes ``OUT/table1_<resolution>.json`` and the figures ``FIGURES/table1_u1_vs_x2.png`` (the
paper's Fig. 2: u1 against x2 at several x1 on the plane x3 = 0) and
``FIGURES/table1_u1_vs_x1.png`` (the paper's Fig. 3: u1 against x1 at x2 = 1.5, x3 = 0). The
shipped ones: ``--out results/studies --figures docs/figures``.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from micropump_env.studies import run_table1
from solvers.exact import poiseuille_slit
from solvers.io import save_figure_atomic, write_json_atomic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="default", choices=["coarse", "default", "fine"])
    ap.add_argument("--out", default="out", metavar="DIR",
                    help="folder for the JSON (default: ./out)")
    ap.add_argument("--figures", metavar="DIR",
                    help="folder for the figures (default: OUT/figures)")
    args = ap.parse_args()
    figures = args.figures or os.path.join(args.out, "figures")
    r = run_table1(args.resolution, profiles=True, progress=True)
    os.makedirs(figures, exist_ok=True)
    path = os.path.join(args.out, f"table1_{args.resolution}.json")
    write_json_atomic(path, r)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pr = r["profiles"]
    x2 = np.array(pr["x2"])
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for label, u in pr["u1_vs_x2"].items():
        ax.plot(u, x2, label=label)
    ax.plot(poiseuille_slit(x2, 0.2, 1.0, 3.5), x2, "k:", label="no particles")
    ax.set_xlabel("u1 (um/s)")
    ax.set_ylabel("x2 (um)")
    ax.set_title(f"u1 against x2 on x3 = 0 (FCM, N = {r['N']})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, os.path.join(figures, "table1_u1_vs_x2.png"), dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 3.8))
    ax.plot(pr["x1"], pr["u1_vs_x1_at_x2_1.5"], label="FCM")
    ax.axhline(poiseuille_slit(1.5, 0.2, 1.0, 3.5), color="k", ls=":", label="no particles")
    for xp in (6.0, 10.0):
        ax.axvspan(xp - 1, xp + 1, color="gray", alpha=0.15)
    ax.set_xlabel("x1 (um)")
    ax.set_ylabel("u1 (um/s)")
    ax.set_title("u1 against x1 at x2 = 1.5, x3 = 0 (particles shaded)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, os.path.join(figures, "table1_u1_vs_x1.png"), dpi=120)
    plt.close(fig)
    r.pop("history")
    r.pop("profiles")
    print(json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
