"""Closed-loop tip tracking in the path experiments: the controller's model, the tracker, the comparison.

``telecath experiment paths --control closed`` runs every scenario twice, open loop (the paper's 1:1
joint mapping) and closed loop (the master commands tip targets, the follower's
:class:`follower_site.tip_control.TipController` tracks them from a simulated NDI-Aurora-like tracker,
:mod:`sim.tracker`), and reports both side by side (docs/closed_loop.md).

**The controller is not given the plant.** The plant is the follower's simulated catheter: the tip
map *with* the scenario's 2 g marker, the shipped knob model, the shaft play set on the command line.
The controller's model is the bare catheter's tip map (it does not know the marker's 6.5 mm of sag)
and knob and play parameters scaled by ``model_scale`` (1: the nominal identification; the robustness
tests use 0.7 and 1.3).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from sim.tracker import AURORA_NOISE_MM, AURORA_RATE_HZ, DEFAULT_LATENCY_S, TrackerConfig
from telecath.core.errors import UserError
from telecath.core.joints import JointLimits

CONTROL_MODES = ("open", "closed")
CLOSED_SPEED_FRACTION = 0.5  # both modes of a comparison run at this fraction of the speed limits (see below)


@dataclass(frozen=True)
class ClosedLoopSettings:
    """The closed-loop part of a run. ``model_scale``: (dead zone, hysteresis, shaft play) of the
    controller's model relative to the plant's; ``tracker``: the simulated tracker;
    ``speed_fraction``: the scenario's speed (of the joint speed limits) in both modes of a
    comparison, None: the scenario's own. The controller needs headroom above the operator's joint
    speeds to take up the shaft play at a reversal and to cross the knob's dead zone: at the
    scenarios' 0.9 it has 10 %."""

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    model_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    speed_fraction: float | None = CLOSED_SPEED_FRACTION
    marker_known: bool = False  # True: the controller's map has the marker too (its model is then exact)
    fallback_hold_s: float = 2.0  # open loop on the model for this long without the tracker -> HOLD tracker_lost


def tracker_config(rate_hz: float = AURORA_RATE_HZ, latency_s: float = DEFAULT_LATENCY_S,
                   noise_mm: float = AURORA_NOISE_MM, dropout: float = 0.0, seed: int = 0) -> TrackerConfig:
    try:
        return TrackerConfig(rate_hz=rate_hz, latency_s=latency_s, noise_mm=noise_mm, dropout=dropout, seed=seed)
    except ValueError as exc:
        field_name, _, problem = str(exc).removeprefix("tracker ").partition(": ")
        if field_name == "latency_s":  # the flag is in ms
            raise UserError(f"--tracker-latency: must be >= 0 and < 1000 ms, got {latency_s * 1e3:g}") from None
        raise UserError(f"{_TRACKER_FLAGS.get(field_name, '--tracker-*')}: {problem or exc}") from None


_TRACKER_FLAGS = {"rate_hz": "--tracker-rate", "noise_mm": "--tracker-noise", "dropout": "--tracker-dropout"}


def controller_model(settings: ClosedLoopSettings, play_t_mm: float, play_r_deg: float, marker_g: float):
    """The controller's :class:`~follower_site.tip_control.TipModel` (see the module docstring)."""
    from follower_site.tip_control import TipModel
    from sim.catheter.knob import DEFAULT_KNOB
    from sim.catheter.transmission import TransmissionParams
    from sim.tip_map_data import load_default_tip_map

    dead, hyst, play = settings.model_scale
    tip_map, _ = load_default_tip_map(marker_g=marker_g if settings.marker_known else 0.0)
    knob = replace(DEFAULT_KNOB, dead_zone_deg=DEFAULT_KNOB.dead_zone_deg * dead,
                   play_weights=tuple(min(w * hyst, 0.95 / len(DEFAULT_KNOB.play_weights))
                                      for w in DEFAULT_KNOB.play_weights))
    return TipModel.of(tip_map, knob, TransmissionParams.of(play_t_mm * play, play_r_deg * play))


def feeder_reach_mm(device) -> float | None:
    """The handler T a mechanism follower's feeder reaches without a regrip: its cart stroke from the
    homed pose (T = 0, the cart at its rear end). None: a follower without a feeder."""
    from follower_site.device import MechanismReporting

    if not isinstance(device, MechanismReporting):
        return None
    return getattr(getattr(device, "config", None), "stroke_mm", None)


def tip_controller(settings: ClosedLoopSettings, limits: JointLimits, play_t_mm: float, play_r_deg: float,
                   marker_g: float, feeder_reach_mm: float | None = None):
    """``feeder_reach_mm``: the handler T the follower's feeder reaches without a regrip (the mechanism's cart
    stroke from its homed pose; None: a follower without one). It is the mechanism's geometry, not the
    catheter's: the controller knows it exactly."""
    from follower_site.tip_control import TipControlConfig, TipController

    return TipController(controller_model(settings, play_t_mm, play_r_deg, marker_g), limits,
                         TipControlConfig(measurement_noise_cm=max(settings.tracker.noise_mm, 0.1) / 10.0,
                                          feeder_reach_mm=feeder_reach_mm,
                                          fallback_hold_s=settings.fallback_hold_s))


def tip_space():
    """The design kinematics the master maps setpoints to tip targets with."""
    from master_site.mapping import TipSpace
    from sim.catheter.kinematics import CatheterKinematics

    return TipSpace.of(CatheterKinematics())


__all__ = ["CONTROL_MODES", "ClosedLoopSettings", "tracker_config", "controller_model", "tip_controller", "tip_space"]


# ----------------------------------------------------------------------------- the comparison report
PLANES = ("x-y", "x-z", "y-z")


def comparison_rows(open_results: list[dict], closed_results: list[dict]) -> list[dict]:
    """One row per (cell, path scenario, plane): open and closed MEE/MAE (time-aligned, cm) and the ratio."""
    rows = []
    for label, name, o, c in _paired_scenarios(open_results, closed_results, "time_aligned"):
        for plane in PLANES:
            oe, ce = o["time_aligned"][plane], c["time_aligned"][plane]
            rows.append({"cell": label, "scenario": name, "plane": plane,
                         "open_mee_cm": oe["mee_cm"], "open_mae_cm": oe["mae_cm"],
                         "closed_mee_cm": ce["mee_cm"], "closed_mae_cm": ce["mae_cm"],
                         "ratio": oe["mee_cm"] / ce["mee_cm"] if ce["mee_cm"] > 0 else None,
                         "closed_holds": c.get("follower_holds")})
    return rows


def _paired_scenarios(open_results: list[dict], closed_results: list[dict], key: str):
    """(cell label, scenario name, open result, closed result) for each scenario both runs have with ``key``."""
    for o_cell, c_cell in zip(open_results, closed_results):
        label = ", ".join(f"{k}={v}" for k, v in o_cell["cell"].items()) or impairment_label(o_cell.get("impairment"))
        for name, o in o_cell["scenarios"].items():
            c = c_cell["scenarios"].get(name)
            if c is not None and key in o:
                yield label, name, o, c


def approach_rows(open_results: list[dict], closed_results: list[dict]) -> list[dict]:
    """One row per (cell, approaching scenario, point): the distance of the dwell's end to the ideal point
    (cm), open and closed, and where each got to (mean over repeats, world cm)."""
    rows = []
    for label, name, o, c in _paired_scenarios(open_results, closed_results, "approach"):
        for oa, ca in zip(o["approach"], c["approach"]):
            rows.append({"cell": label, "scenario": name, "point": oa["point"], "ideal_cm": oa["ideal_cm"],
                         "open_mean_cm": oa["mean_cm"], "closed_mean_cm": ca["mean_cm"],
                         "open_error_cm": oa["error_to_ideal_cm"], "closed_error_cm": ca["error_to_ideal_cm"]})
    return rows


def approach_figure(plt, rows: list[dict], png) -> None:
    """Ideal points and where open and closed loop got to, per plane, each joined to its ideal point."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    for ax, (i, j), plane in zip(axes, ((0, 1), (0, 2), (1, 2)), PLANES):
        for k, r in enumerate(rows):
            ideal = r["ideal_cm"]
            ax.plot(ideal[i], ideal[j], "kx", ms=8, label="ideal" if k == 0 else None)
            for key, style, mode in (("open_mean_cm", "o", "open loop"), ("closed_mean_cm", "s", "closed loop")):
                got = r[key]
                if got is None:
                    continue
                color = "tab:red" if mode == "open loop" else "tab:blue"
                ax.plot([ideal[i], got[i]], [ideal[j], got[j]], "-", color=color, lw=0.8)
                ax.plot(got[i], got[j], style, color=color, mfc="none", label=mode if k == 0 else None)
            ax.annotate(",".join(f"{v:g}" for v in r["point"]), (ideal[i], ideal[j]), fontsize=7,
                        textcoords="offset points", xytext=(4, 4))
        _label_plane(ax, plane, f"approaching: {plane}")
    _save_planes(plt, fig, axes, png)


def _label_plane(ax, plane: str, title: str) -> None:
    ax.set_xlabel(f"{plane[0]} (cm)")
    ax.set_ylabel(f"{plane[2]} (cm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)


def _save_planes(plt, fig, axes, png) -> None:
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def impairment_label(impairment: dict | None) -> str:
    """The impairment of a run that is not a sweep cell (the --delay/--loss... flags), in words."""
    m2f, f2m = (impairment or {}).get("master_to_follower", "none"), (impairment or {}).get("follower_to_master", "none")
    if m2f == f2m:
        return "no impairment" if m2f == "none" else f"both ways: {m2f}"
    return f"m2f: {m2f}; f2m: {f2m}"


def comparison_markdown(rows: list[dict], settings: ClosedLoopSettings, figures: list[str] = (),
                        approach: list[dict] = ()) -> str:
    t = settings.tracker
    lines = ["# Closed- vs open-loop tip tracking", "",
             f"Tracker: {t.source}, {t.rate_hz:g} Hz, {t.latency_s * 1e3:g} ms latency, {t.noise_mm:g} mm noise per "
             f"axis, dropout {t.dropout:g}. Controller model scale (dead zone, hysteresis, shaft play): "
             f"{settings.model_scale}; marker known to the controller: {settings.marker_known}. Both modes at "
             f"speed fraction {settings.speed_fraction}. Time-aligned errors, cm (docs/closed_loop.md).", "",
             "| cell | path | plane | open MEE | open MAE | closed MEE | closed MAE | open/closed | closed HOLDs |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        ratio = f"{r['ratio']:.1f}x" if r["ratio"] is not None else "-"
        lines.append(f"| {r['cell']} | {r['scenario']} | {r['plane']} | {r['open_mee_cm']:.3f} | "
                     f"{r['open_mae_cm']:.3f} | {r['closed_mee_cm']:.3f} | {r['closed_mae_cm']:.3f} | {ratio} | "
                     f"{r['closed_holds']} |")
    if approach:
        lines += ["", "Approaching: distance of the dwell's end to the ideal point (cm, mean over repeats):", "",
                  "| cell | point (T, R, B) | open | closed | open/closed |", "|---|---|---:|---:|---:|"]
        for r in approach:
            o, c = r["open_error_cm"], r["closed_error_cm"]
            ratio = f"{o / c:.1f}x" if o is not None and c else "-"
            lines.append(f"| {r['cell']} | ({', '.join(f'{v:g}' for v in r['point'])}) | "
                         f"{'-' if o is None else f'{o:.3f}'} | {'-' if c is None else f'{c:.3f}'} | {ratio} |")
    if figures:
        lines += ["", "Desired, open- and closed-loop tip per plane (paths), and where each approach ended:", ""]
        lines += [f"![{Path(f).stem}]({Path(f).name})" for f in figures]
    return "\n".join(lines) + "\n"


def overlay_figure(plt, name: str, open_plot: dict, closed_plot: dict, png) -> None:
    """Desired path, open-loop and closed-loop tips in the x-y, x-z and y-z planes (like fig. OL)."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    for ax, (i, j), plane in zip(axes, ((0, 1), (0, 2), (1, 2)), PLANES):
        ax.plot(open_plot["path"][:, i], open_plot["path"][:, j], "k-", lw=2, label="desired")
        ax.plot(open_plot["measured"][:, i], open_plot["measured"][:, j], "-", color="tab:red", lw=0.8, alpha=0.8,
                label="open loop")
        ax.plot(closed_plot["measured"][:, i], closed_plot["measured"][:, j], "-", color="tab:blue", lw=0.8,
                alpha=0.8, label="closed loop")
        _label_plane(ax, plane, f"{name}: {plane}")
    _save_planes(plt, fig, axes, png)


def write_comparison(out, open_results: list[dict], closed_results: list[dict], settings: ClosedLoopSettings,
                     plots: bool = True) -> dict:
    """``out/closed_loop.md``, ``closed_loop.csv`` and ``<scenario>_open_vs_closed[_<cell>].png`` (per sweep
    cell: the overlaid paths, or where each approach ended); the rows, the approach rows and the figures."""
    import csv

    out = Path(out)
    rows = comparison_rows(open_results, closed_results)
    approach = approach_rows(open_results, closed_results)
    with open(out / "closed_loop.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["cell"])
        writer.writeheader()
        writer.writerows(rows)
    figures = []
    if plots:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            plt = None
        if plt is not None:
            for o_cell, c_cell in zip(open_results, closed_results):
                suffix = "_".join(f"{k}-{v}".replace("%", "pct") for k, v in o_cell["cell"].items())
                for name, o in o_cell["scenarios"].items():
                    c = c_cell["scenarios"].get(name, {})
                    if "_plot" in o and "_plot" in c:
                        png = out / f"{name}_open_vs_closed{'_' + suffix if suffix else ''}.png"
                        overlay_figure(plt, name, o["_plot"], c["_plot"], png)
                        figures.append(str(png))
                    elif "approach" in o and "approach" in c:
                        png = out / f"{name}_open_vs_closed{'_' + suffix if suffix else ''}.png"
                        approach_figure(plt, approach_rows([{**o_cell, "scenarios": {name: o}}],
                                                           [{**c_cell, "scenarios": {name: c}}]), png)
                        figures.append(str(png))
    (out / "closed_loop.md").write_text(comparison_markdown(rows, settings, figures, approach), encoding="utf-8")
    return {"rows": rows, "approach": approach, "figures": figures}
