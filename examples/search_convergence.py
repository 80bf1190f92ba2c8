"""Best flux so far against evaluations (and against periods simulated) of drive searches:
CMA-ES and the gradient search read from their ``log.json``, on one figure.

    python examples/search_convergence.py results/cmaes/wave-K3_caseV_400ev \\
        results/gradient/wave-K3_caseV_lbfgs --out docs/figures/search_convergence_caseV.png
"""

from __future__ import annotations

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from solvers.io import save_figure_atomic  # noqa: E402


def best_so_far(folder: str) -> tuple[str, np.ndarray]:
    """(label, best Q/(a^3 omega) after each evaluation) of a search folder."""
    with open(os.path.join(folder, "log.json")) as f:
        log = json.load(f)
    key = "Q_over_a3omega" if "Q_over_a3omega" in log[0] else "score"
    q = np.array([r[key] if r[key] is not None else np.nan for r in log], dtype=float)
    label = "gradient (L-BFGS-B)" if key == "Q_over_a3omega" else "CMA-ES"
    return label, np.fmax.accumulate(np.where(np.isfinite(q), q, -np.inf))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="search folders with a log.json")
    ap.add_argument("--out", required=True, help="the figure (PNG)")
    a = ap.parse_args()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for folder in a.folders:
        label, q = best_so_far(folder)
        ax.plot(np.arange(1, len(q) + 1), q, label=f"{label}: {os.path.basename(folder)}")
    ax.set_xscale("log")
    ax.set_xlabel("evaluations (episodes of 2 periods; gradient: each with its backward pass)")
    ax.set_ylabel("best pumped Q / (a^3 omega) so far")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    cmd = "python examples/search_convergence.py " + " ".join(a.folders) + f" --out {a.out}"
    fig.text(0.01, 0.005, cmd, fontsize=5, family="monospace")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    save_figure_atomic(fig, a.out, dpi=150)
    print(a.out)


if __name__ == "__main__":
    main()
