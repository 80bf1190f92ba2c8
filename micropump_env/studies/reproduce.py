"""The paper's pump studies, run end to end: Table 2 (cases I-V), the reduced-vs-paper check,
Figure 5 (Q(t) of case V), Figure 7 (net flux against the x3 width, case V) and Figure 9
(Q(t) of the gear pump). ``micropump reproduce`` calls ``reproduce``."""

from __future__ import annotations

import json
import os

import numpy as np

from solvers.io import (
    run_folder,
    save_figure_atomic,
    user_interrupts,
    write_atomic,
    write_json_atomic,
)

from ..pumps import PAPER_TABLE2, PRESETS, PeristalticConfig
from .runs import check_periods, run_gear, run_peristaltic

__all__ = ["MANIFEST", "PARTIAL", "REPORT", "RESULTS", "WIDTHS", "peristaltic_case", "reproduce"]

WIDTHS = (4.0, 6.0, 8.0, 12.0, 16.0, 20.0)
REPORT = "report.md"
RESULTS = "results.json"
PARTIAL = "partial.json"  # the studies an interrupted run finished
# what a run writes into its folder (solvers.io.run_folder)
MANIFEST = (REPORT, RESULTS, PARTIAL, "fig5_Q_case_V.png", "fig7_width.png", "fig9_gear.png",
            "peristaltic_caseII.vtk", "gear.vtk")


def peristaltic_case(case: str, preset: str, periods: int = 4, **over) -> tuple[object, dict]:
    """One Table 2 row: the pump and its summary, with the Q(t) history and the paper's
    value."""
    pump, r = run_peristaltic(PeristalticConfig(case=case, preset=preset, **over), periods)
    row = {"case": case, "preset": preset, "Q_over_a3omega": r["Q_over_a3omega"], "P": r["P"],
           "periods_run": r["periods_run"], "periods_averaged": r["averaged_periods"],
           "amplitude": r["amplitude"], "paper": PAPER_TABLE2.get(case),
           "t": list(pump.t_hist), "Q": list(pump.Q_hist), "seconds": r["seconds"],
           "a3omega": pump.a3omega, **over}
    return pump, row


class _Progress:
    def __init__(self, total: int, desc: str, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc)

    def tick(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def reproduce(preset: str = "reduced", out: str = "reproduce", vtk: bool = False,
              progress: bool = True, widths: tuple = WIDTHS, periods: int = 4) -> dict:
    """Run every study at ``preset`` and write ``report.md``, its figures, ``results.json`` and
    (with ``vtk``) the final flow fields of case II and of the gear pump into ``out``, which it
    holds locked (``solvers.io.run_folder``). Refuses, before computing anything, bad
    arguments, a folder with files of its own and a folder that already holds a report (an
    interrupted run's ``partial.json`` is started over). On Ctrl-C the studies finished so far
    go to ``partial.json`` before the KeyboardInterrupt goes on."""
    periods = check_periods(periods)
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r}: must be one of {sorted(PRESETS)}")
    widths = tuple(float(w) for w in widths)
    if not widths or not all(np.isfinite(w) and w > 0 for w in widths):
        raise ValueError(f"widths={widths!r}: need positive x3 widths")
    with run_folder(out, "reproduce", MANIFEST, what="report", may_replace=(PARTIAL,)):
        res: dict = {"preset": preset, "table2": []}
        try:
            with user_interrupts():
                return _reproduce(res, preset, out, vtk, progress, widths, periods)
        except KeyboardInterrupt:
            if res["table2"]:
                write_json_atomic(os.path.join(out, PARTIAL), {**_slim(res), "complete": False})
            raise


def _slim(res: dict) -> dict:
    """``res`` as JSON, without the Q(t) histories."""
    slim = json.loads(json.dumps(res, default=float))
    for r in [*slim["table2"], *([slim["gear"]] if "gear" in slim else [])]:
        r.pop("t", None)
        r.pop("Q", None)
    return slim


def _reproduce(res: dict, preset: str, out: str, vtk: bool, progress: bool, widths: tuple,
               periods: int) -> dict:
    bar = _Progress(len(PAPER_TABLE2) + 1 + len(widths) + 1, f"reproduce ({preset})", progress)
    try:
        for case in PAPER_TABLE2:
            pump, row = peristaltic_case(case, preset, periods)
            if case == "II":
                pump_II = pump
            res["table2"].append(row)
            bar.tick()
        res["case_II_other_preset"] = _other_preset(preset, periods)
        bar.tick()
        res["width_study"] = []
        for W3 in widths:
            res["width_study"].append(_width_row(preset, periods, W3))
            bar.tick()
        gear, res["gear"] = _gear(preset, periods)
        bar.tick()
    finally:
        bar.close()
    _figures(res, out)
    if vtk:
        from solvers.vtk import write_vtk

        write_vtk(os.path.join(out, "peristaltic_caseII.vtk"), pump_II.ops, pump_II.sim.ns.u,
                  title="peristaltic pump case II, final field")
        write_vtk(os.path.join(out, "gear.vtk"), gear.ops, gear.sim.ns.u,
                  title="gear pump, final field")
    _report(res, out)
    slim = _slim(res)
    write_json_atomic(os.path.join(out, RESULTS), slim)
    if os.path.exists(os.path.join(out, PARTIAL)):
        os.unlink(os.path.join(out, PARTIAL))
    return slim


def _other_preset(preset: str, periods: int) -> dict:
    """Case II at the other preset (the reduced preset's faithfulness)."""
    other = "paper" if preset == "reduced" else "reduced"
    _, r = peristaltic_case("II", other, periods)
    return {k: r[k] for k in ("preset", "Q_over_a3omega", "P", "amplitude", "seconds")}


def _width_row(preset: str, periods: int, W3: float) -> dict:
    """Case V in a channel of x3 width W3 (about 2 um elements in x3)."""
    K3 = max(2, int(round(W3 / 2)))
    _, r = peristaltic_case("V", preset, periods, W3=W3, elements=(12, 3, K3))
    return {k: r[k] for k in ("W3", "Q_over_a3omega", "P", "amplitude", "seconds")}


def _gear(preset: str, periods: int) -> tuple[object, dict]:
    g, r = run_gear(preset, periods)
    per = r["period_means"]
    return g, {"Q_over_a3omega": r["Q_over_a3omega"], "period_means": per,
               "noise_over_a3omega": float(abs(per[-1] - per[-2])),
               "orbit_deviation": r["orbit_deviation"], "t": list(g.t_hist),
               "Q": list(g.Q_hist), "a3omega": g.a3omega}


def _figures(res: dict, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def plot_Q(r: dict, title: str, name: str) -> None:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(r["t"], np.array(r["Q"]) / r["a3omega"])
        ax.axhline(r["Q_over_a3omega"], color="k", ls=":", label="mean over the last periods")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("Q / (a^3 omega)")
        ax.set_title(title)
        ax.legend()
        fig.tight_layout()
        save_figure_atomic(fig, os.path.join(out, name), dpi=120)
        plt.close(fig)

    v = next(r for r in res["table2"] if r["case"] == "V")
    plot_Q(v, "peristaltic pump, case V (paper Figure 5)", "fig5_Q_case_V.png")
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    W = [r["W3"] for r in res["width_study"]]
    ax.plot(W, [-r["Q_over_a3omega"] for r in res["width_study"]], "o-")
    ax.set_xlabel("channel width x3 (um)")
    ax.set_ylabel("net flux -Q / (a^3 omega)")
    ax.set_title("case V against x3 width (paper Figure 7)")
    fig.tight_layout()
    save_figure_atomic(fig, os.path.join(out, "fig7_width.png"), dpi=120)
    plt.close(fig)
    plot_Q(res["gear"], "gear pump, T = 4 (paper Figure 9)", "fig9_gear.png")


def _report(res: dict, out: str) -> None:
    lines = [f"# micropump reproduction ({res['preset']} preset)", "",
             "## Table 2: Q/(a^3 omega), the paper's sinusoidal drive", "",
             "| case | paper | ours | |ours|/paper - 1 | in wave direction | P | amplitude |",
             "|---|---|---|---|---|---|---|"]
    for r in res["table2"]:
        q = r["Q_over_a3omega"]
        lines.append(f"| {r['case']} | {r['paper']:.2f} | {q:.3f} | "
                     f"{abs(q) / r['paper'] - 1:+.0%} | {'yes' if q < 0 else 'no'} | "
                     f"{r['P']:.4g} | {r['amplitude']:.3f} |")
    o = res["case_II_other_preset"]
    mine = next(r for r in res["table2"] if r["case"] == "II")["Q_over_a3omega"]
    lines += ["", f"Case II at the {o['preset']} preset: {o['Q_over_a3omega']:.3f} "
              f"({mine / o['Q_over_a3omega'] - 1:+.1%} from this preset's {mine:.3f}).", "",
              "## Figure 5: Q(t), case V", "", "![fig5](fig5_Q_case_V.png)", "",
              "## Figure 7: net flux against the x3 width, case V", "",
              "| W3 (um) | Q/(a^3 omega) |", "|---|---|"]
    lines += [f"| {r['W3']:g} | {r['Q_over_a3omega']:.3f} |" for r in res["width_study"]]
    g = res["gear"]
    lines += ["", "![fig7](fig7_width.png)", "", "## Figure 9: the gear pump", "",
              f"Net Q/(a^3 omega) = {g['Q_over_a3omega']:.3f}; period-to-period change "
              f"(numerical noise) {g['noise_over_a3omega']:.1e}; orbit deviation "
              f"{g['orbit_deviation']:.3f} um.", "", "![fig9](fig9_gear.png)", ""]
    write_atomic(os.path.join(out, REPORT), "\n".join(lines))
