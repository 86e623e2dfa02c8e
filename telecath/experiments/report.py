"""Reports of ``telecath experiment paths``: summary dict (the JSON), Markdown, CSV, PNG figures.

Pure where it can be: :func:`build_summary` turns analysed runs into the summary, the
writers only format it. Figures need the optional ``plot`` extra (matplotlib); without it
they are skipped with a note in the report and on stderr, never an error.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from telecath.experiments.metrics import PLANES, mean_over_planes

# The paper's tab:errors (cm): path -> plane -> (MEE, MAE).
PAPER_ERRORS: dict[str, dict[str, tuple[float, float]]] = {
    "circular": {"x-y": (1.09, 1.34), "x-z": (0.86, 1.05), "y-z": (0.81, 1.00)},
    "infinity": {"x-y": (0.64, 0.81), "x-z": (0.83, 0.94), "y-z": (0.89, 0.99)},
    "spiral": {"x-y": (1.53, 1.92), "x-z": (1.14, 1.46), "y-z": (1.33, 1.71)},
}
# The paper's tab:approaching: (T, R, B) -> (mean X, Y, Z cm), (std X, Y, Z as printed).
PAPER_APPROACH: list[tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]] = [
    ((0, 0, 0), (24.517, -3.587, 38.768), (1.61, 0.77, 0.86)),
    ((55, 0, 25), (63.384, -19.983, 52.150), (21.33, 7.74, 11.19)),
    ((10, -90, 0), (34.890, -7.884, 38.851), (12.87, 6.37, 4.64)),
    ((0, 0, -50), (42.903, -10.086, 43.776), (37.32, 16.78, 15.68)),
    ((20, 90, 0), (25.702, -2.331, 35.125), (0.96, 0.57, 0.27)),
    ((25, 90, 0), (31.448, -5.771, 35.342), (6.65, 3.89, 1.64)),
]
ERROR_KINDS = ("time_aligned", "path", "wallclock")
ERROR_TITLES = {"time_aligned": "time-aligned (command being executed)", "path": "path (nearest point, in the plane)",
                "wallclock": "wall-clock (desired at the same instant; includes the link delay)"}


def _r(value, n: int = 3):
    return None if value is None or (isinstance(value, float) and not math.isfinite(value)) else round(value, n)


def _paper_approach(point) -> tuple | None:
    for p, mean, std in PAPER_APPROACH:
        if tuple(float(v) for v in p) == tuple(float(v) for v in point):
            return mean, std
    return None


def _path_entry(res: dict) -> dict:
    entry = {}
    for plane in PLANES:
        ta, pe, wc = res["time_aligned"][plane], res["path"][plane], res["wallclock"][plane]
        entry[plane] = {"mee_cm": _r(ta["mee_cm"]), "mae_cm": _r(ta["mae_cm"]),
                        "path_mee_cm": _r(pe["mee_cm"]), "path_mae_cm": _r(pe["mae_cm"]),
                        "wallclock_mee_cm": _r(wc["mee_cm"]), "wallclock_mae_cm": _r(wc["mae_cm"])}
        paper = PAPER_ERRORS.get(res["scenario"], {}).get(plane)
        if paper:
            entry[plane]["paper_mee_cm"], entry[plane]["paper_mae_cm"] = paper
    entry["3d"] = {"mee_cm": _r(res["time_aligned"]["3d"]["mee_cm"]), "path_mee_cm": _r(res["path"]["3d"]["mee_cm"])}
    return entry


def _cell_summary(cell_result: dict) -> dict:
    paths, approach, runs = {}, [], {}
    for name, res in cell_result["scenarios"].items():
        runs[name] = {k: res[k] for k in ("wall_s", "script_s", "repeats", "frames", "follower_holds", "dropped",
                                          "feeder_faults", "command_age_ms", "start_joints", "recording", "recorder")}
        if res["kind"] == "approach":
            for a in res["approach"]:
                paper = _paper_approach(a["point"])
                approach.append({"point": a["point"], "mean_cm": [_r(v) for v in a["mean_cm"] or []] or None,
                                 "std_cm": [_r(v) for v in a["std_cm"] or []] or None, "n": a["n"],
                                 "ideal_cm": [_r(v) for v in a["ideal_cm"]],
                                 "error_to_ideal_cm": _r(a["error_to_ideal_cm"]),
                                 "paper_mean_cm": list(paper[0]) if paper else None,
                                 "paper_std": list(paper[1]) if paper else None})
        else:
            paths[name] = _path_entry(res)
    return {"paths": paths, "approach": approach, "runs": runs}


def build_summary(results: list[dict], axes, wall_s: float, rate_hz: float, follower_device: str, limits,
                  out: Path) -> dict:
    """The JSON summary. Without a sweep: ``paths.<name>.<plane>.{mee_cm, mae_cm, path_*, wallclock_*}``,
    ``approach[i].{mean_cm, std_cm}``; with one, also ``sweep[i]`` (the cell's values and the same per cell)."""
    first = _cell_summary(results[0])
    summary = {"experiment": "paths", **first, "wall_s": round(wall_s, 1), "rate_hz": rate_hz,
               "follower_device": follower_device, "speed_limits": list(limits.max_speed.as_tuple()),
               "impairment": results[0]["impairment"], "out": str(out)}
    if axes:
        summary["sweep_axes"] = {name: values for name, values in axes}
        summary["sweep"] = []
        for res in results:
            cell = _cell_summary(res)
            entry = {"cell": res["cell"], "impairment": res["impairment"], "paths": cell["paths"], "runs": cell["runs"]}
            for name, path in cell["paths"].items():
                entry.setdefault("mean_over_planes", {})[name] = {
                    "time_aligned_mee_cm": _r(mean_over_planes({p: {"v": path[p]["mee_cm"]} for p in PLANES}, "v")),
                    "path_mee_cm": _r(mean_over_planes({p: {"v": path[p]["path_mee_cm"]} for p in PLANES}, "v")),
                    "wallclock_mee_cm": _r(mean_over_planes({p: {"v": path[p]["wallclock_mee_cm"]} for p in PLANES},
                                                            "v")),
                }
            if cell["approach"]:
                entry["approach"] = cell["approach"]
            summary["sweep"].append(entry)
    return summary


# ----------------------------------------------------------------------------- Markdown / CSV
def _fmt(value, n: int = 2) -> str:
    return "–" if value is None else f"{value:.{n}f}"


def markdown(summary: dict, figures: list[str], figures_note: str | None) -> str:
    lines = ["# telecath experiment paths", ""]
    lines.append(f"Follower device `{summary['follower_device']}`, loops at {summary['rate_hz']:g} Hz, speed limits "
                 f"{summary['speed_limits']} (mm/s, deg/s, deg/s), impairment `{summary['impairment']}`; "
                 f"total wall time {summary['wall_s']:.0f} s. Errors in cm; definitions in docs/experiments.md.")
    if summary.get("shaft_play"):
        play = summary["shaft_play"]
        lines[-1] += (f" Shaft transmission play {play['translation_mm']:g} mm / {play['rotation_deg']:g} deg "
                      "(docs/catheter.md).")
    if summary.get("control") == "closed":
        lines[-1] += (" **Closed loop**: these are the closed-loop runs (tip targets tracked at the follower from "
                      "the simulated tracker); closed_loop.md has them beside open loop (docs/closed_loop.md).")
    lines.append("")
    if summary["paths"]:
        lines += ["## Path tracking: ours vs. the paper (tab:errors)", "",
                  "MEE/MAE time-aligned (the command the follower was executing), path (nearest point of the desired "
                  "path in that plane) and the paper's.", "",
                  "| path | plane | MEE | MAE | path MEE | path MAE | paper MEE | paper MAE |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]
        for name, path in summary["paths"].items():
            for plane in PLANES:
                e = path[plane]
                lines.append(f"| {name} | {plane} | {_fmt(e['mee_cm'])} | {_fmt(e['mae_cm'])} | "
                             f"{_fmt(e['path_mee_cm'])} | {_fmt(e['path_mae_cm'])} | {_fmt(e.get('paper_mee_cm'))} | "
                             f"{_fmt(e.get('paper_mae_cm'))} |")
        lines.append("")
    if summary["approach"]:
        lines += ["## Approaching: ours vs. the paper (tab:approaching)", "",
                  "Mean and sample standard deviation over the repeats of the tip position at the end of each dwell "
                  "(cm); the paper's standard deviations as printed.", "",
                  "| (T, R, B) | mean X | Y | Z | std X | Y | Z | ideal X | Y | Z | paper X | Y | Z | paper std X | Y "
                  "| Z |", "|---|" + "---:|" * 15]
        for a in summary["approach"]:
            mean, std = a["mean_cm"] or [None] * 3, a["std_cm"] or [None] * 3
            pm, ps = a["paper_mean_cm"] or [None] * 3, a["paper_std"] or [None] * 3
            point = "(" + ", ".join(f"{v:g}" for v in a["point"]) + ")"
            lines.append(f"| {point} | " + " | ".join(_fmt(v, 3) for v in mean) + " | "
                         + " | ".join(_fmt(v, 3) for v in std) + " | " + " | ".join(_fmt(v, 3) for v in a["ideal_cm"])
                         + " | " + " | ".join(_fmt(v, 3) for v in pm) + " | " + " | ".join(_fmt(v, 2) for v in ps)
                         + " |")
        lines.append("")
    lines += ["## Runs", "", "| scenario | repeats | script s | wall s | frames | follower HOLDs | feeder faults | "
              "command age ms | drops | recording |", "|---|---:|---:|---:|---:|---:|---|---:|---|---|"]
    for name, r in summary["runs"].items():
        lines.append(f"| {name} | {r['repeats']} | {r['script_s']:.1f} | {r['wall_s']:.1f} | {r['frames']} | "
                     f"{r['follower_holds']} | {', '.join(r['feeder_faults']) or '–'} | "
                     f"{_fmt(r['command_age_ms'])} | "
                     f"{r['dropped'] or {}} | `{r['recording']}` |")
    lines.append("")
    if summary.get("sweep"):
        lines += ["## Sweep", "", "Mean over the three planes of the MEE (cm): time-aligned, path, wall-clock; per "
                  "plane in sweep.csv.", ""]
        names = list(summary["sweep"][0].get("mean_over_planes", {}))
        header = "| " + " | ".join(summary["sweep_axes"]) + " | " + " | ".join(
            f"{n} time-aligned | {n} path | {n} wall-clock | {n} wall s" for n in names) + " |"
        lines += [header, "|" + "---|" * len(summary["sweep_axes"]) + "---:|" * (4 * len(names))]
        for cell in summary["sweep"]:
            row = [cell["cell"][k] for k in summary["sweep_axes"]]
            for n in names:
                m = cell["mean_over_planes"][n]
                row += [_fmt(m["time_aligned_mee_cm"], 3), _fmt(m["path_mee_cm"], 3), _fmt(m["wallclock_mee_cm"], 3),
                        f"{cell['runs'][n]['wall_s']:.0f}"]
            lines.append("| " + " | ".join(str(v) for v in row) + " |")
        lines.append("")
    lines += ["## Figures", ""]
    if figures_note:
        lines.append(figures_note)
    lines += [f"![{Path(f).stem}]({Path(f).name})" for f in figures]
    return "\n".join(lines) + "\n"


def write_csv(out: Path, summary: dict) -> list[str]:
    written = []
    if summary["paths"]:
        path = out / "errors.csv"
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["path", "plane", "mee_cm", "mae_cm", "path_mee_cm", "path_mae_cm", "wallclock_mee_cm",
                        "wallclock_mae_cm", "paper_mee_cm", "paper_mae_cm"])
            for name, p in summary["paths"].items():
                for plane in PLANES:
                    e = p[plane]
                    w.writerow([name, plane, e["mee_cm"], e["mae_cm"], e["path_mee_cm"], e["path_mae_cm"],
                                e["wallclock_mee_cm"], e["wallclock_mae_cm"], e.get("paper_mee_cm"),
                                e.get("paper_mae_cm")])
        written.append(str(path))
    if summary["approach"]:
        path = out / "approach.csv"
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["T_mm", "R_deg", "B_deg", "mean_x_cm", "mean_y_cm", "mean_z_cm", "std_x_cm", "std_y_cm",
                        "std_z_cm", "n", "paper_mean_x_cm", "paper_mean_y_cm", "paper_mean_z_cm"])
            for a in summary["approach"]:
                w.writerow([*a["point"], *(a["mean_cm"] or [None] * 3), *(a["std_cm"] or [None] * 3), a["n"],
                            *(a["paper_mean_cm"] or [None] * 3)])
        written.append(str(path))
    if summary.get("sweep"):
        path = out / "sweep.csv"
        axes = list(summary["sweep_axes"])
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow([*axes, "path", "plane", "time_aligned_mee_cm", "time_aligned_mae_cm", "path_mee_cm",
                        "path_mae_cm", "wallclock_mee_cm", "wallclock_mae_cm", "wall_s", "follower_holds"])
            for cell in summary["sweep"]:
                for name, p in cell["paths"].items():
                    for plane in PLANES:
                        e = p[plane]
                        w.writerow([*(cell["cell"][a] for a in axes), name, plane, e["mee_cm"], e["mae_cm"],
                                    e["path_mee_cm"], e["path_mae_cm"], e["wallclock_mee_cm"], e["wallclock_mae_cm"],
                                    cell["runs"][name]["wall_s"], cell["runs"][name]["follower_holds"]])
        written.append(str(path))
    return written


# ----------------------------------------------------------------------------- figures
PLOT_MISSING = ("figures skipped: matplotlib is not installed; `pip install 'telecath[plot]'` and run again "
                "to get the PNG figures")


def _matplotlib():
    try:
        import matplotlib  # optional extra: plot

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # optional extra: plot
    except ImportError:
        return None
    return plt


def path_figure(plt, name: str, plot: dict, path_png: Path) -> None:
    """Desired path against every run in the x-y, x-z and y-z planes (the paper's fig:OL layout)."""
    fig, axs = plt.subplots(1, 3, figsize=(13, 4.2))
    desired, measured, repeat = plot["path"], plot["measured"], plot["repeat"]
    for ax, (plane, (a, b)) in zip(axs, PLANES.items()):
        for r in np.unique(repeat):
            sel = repeat == r
            ax.plot(measured[sel, a], measured[sel, b], ".", ms=1.2, alpha=0.6, label=f"run {r + 1}")
        ax.plot(desired[:, a], desired[:, b], "k-", lw=1.4, label="desired (ideal kinematics)")
        ax.set_xlabel(f"{plane[0].upper()}_w (cm)")
        ax.set_ylabel(f"{plane[2].upper()}_w (cm)")
        ax.set_title(f"{name}: {plane}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    handles, labels = axs[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 7), fontsize=8, markerscale=6)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path_png, dpi=120)
    plt.close(fig)


def sweep_figure(plt, summary: dict, path_png: Path) -> None:
    """MEE (mean over planes) against the first swept flag, one line per value of the second."""
    axes = list(summary["sweep_axes"])
    x_name = axes[0]
    x_values = summary["sweep_axes"][x_name]
    series = summary["sweep_axes"][axes[1]] if len(axes) > 1 else [None]
    names = list(summary["sweep"][0].get("mean_over_planes", {}))
    keys = (("time_aligned_mee_cm", "time-aligned"), ("path_mee_cm", "path"), ("wallclock_mee_cm", "wall-clock"))
    fig, axs = plt.subplots(len(names), 3, figsize=(13, 3.8 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        for col, (key, title) in enumerate(keys):
            ax = axs[row][col]
            for s in series:
                ys = []
                for xv in x_values:
                    cell = next(c for c in summary["sweep"] if c["cell"][x_name] == xv
                                and (s is None or c["cell"][axes[1]] == s))
                    ys.append(cell["mean_over_planes"][name][key])
                ax.plot(range(len(x_values)), [float("nan") if y is None else y for y in ys], "o-",
                        label=f"{axes[1]}={s}" if s is not None else None)
            ax.set_xticks(range(len(x_values)), x_values)
            ax.set_xlabel(x_name)
            ax.set_ylabel("MEE, mean of planes (cm)")
            ax.set_title(f"{name}: {title}")
            ax.grid(alpha=0.3)
            if s is not None:
                ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path_png, dpi=120)
    plt.close(fig)


def write_all(out: Path, results: list[dict], axes, summary: dict, plots: bool = True) -> list[str]:
    """Write report.md, the CSVs, summary.json and (if possible) the figures; returns the figure paths."""
    figures: list[str] = []
    note = None
    plt = _matplotlib() if plots else None
    if plots and plt is None:
        note = PLOT_MISSING
        print(f"telecath: {PLOT_MISSING}", file=sys.stderr)
    elif not plots:
        note = "figures skipped (--no-plots)"
    if plt is not None:
        for name, res in results[0]["scenarios"].items():
            if "_plot" in res:
                png = out / f"{name}.png"
                path_figure(plt, name, res["_plot"], png)
                figures.append(str(png))
        if summary.get("sweep"):
            png = out / "sweep.png"
            sweep_figure(plt, summary, png)
            figures.append(str(png))
    write_csv(out, summary)
    (out / "report.md").write_text(markdown(summary, figures, note), encoding="utf-8")
    (out / "summary.json").write_text(json.dumps({**summary, "figures": figures}, indent=1), encoding="utf-8")
    return figures


def print_summary(summary: dict) -> None:
    console = Console()
    if summary["paths"]:
        table = Table(title="path tracking (cm): ours time-aligned / path vs. paper")
        for col in ("path", "plane", "MEE", "MAE", "path MEE", "path MAE", "paper MEE", "paper MAE"):
            table.add_column(col)
        for name, p in summary["paths"].items():
            for plane in PLANES:
                e = p[plane]
                table.add_row(name, plane, _fmt(e["mee_cm"]), _fmt(e["mae_cm"]), _fmt(e["path_mee_cm"]),
                              _fmt(e["path_mae_cm"]), _fmt(e.get("paper_mee_cm")), _fmt(e.get("paper_mae_cm")))
        console.print(table)
    if summary["approach"]:
        table = Table(title="approaching (cm): mean ± std over repeats vs. paper mean")
        for col in ("(T, R, B)", "mean", "std", "paper mean"):
            table.add_column(col)
        for a in summary["approach"]:
            table.add_row(str(tuple(a["point"])), str(a["mean_cm"]), str(a["std_cm"]), str(a["paper_mean_cm"]))
        console.print(table)
    console.print(f"wall time {summary['wall_s']:.0f} s; report in {summary['out']}/report.md")
