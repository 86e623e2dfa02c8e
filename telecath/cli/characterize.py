"""``telecath characterize``: identify catheter stiffness from loading data and simulate it.

Reads ``weight_g,tip_loading_mm,tip_unloading_mm`` rows (default: the paper's ten
cases plus the unloaded case 0), computes the point-based stiffness k = F/delta
(N/m) and the equivalent modulus E = k L^3 / (3 I), fits the trend line, simulates
the tip deflection of both identifications with the Cosserat rod model and prints
the paper's table. With ``--json`` the last stdout line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
from importlib import resources
from pathlib import Path

from rich.console import Console
from rich.table import Table

from telecath.core.errors import UserError

PAPER_DATA = "characterization_paper.csv"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data",
        metavar="FILE.csv",
        help="loading data with columns weight_g,tip_loading_mm,tip_unloading_mm (default: the paper's cases)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object (last line)")
    parser.add_argument("--plot", metavar="FILE.png", help="save force-deflection plot (needs telecath[plot])")
    parser.add_argument(
        "--self-weight",
        action="store_true",
        help="include the catheter's own weight in the simulation (the paper's table does not)",
    )


def _read_data(path: str | None) -> tuple[str, str]:
    if path is None:
        return resources.files("sim").joinpath("data", PAPER_DATA).read_text(encoding="utf-8"), PAPER_DATA
    try:
        return Path(path).read_text(encoding="utf-8"), path
    except FileNotFoundError:
        raise UserError(f"--data: {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"--data: {path}: cannot read ({exc})") from None


def run(args: argparse.Namespace) -> int:
    # start-up: the catheter model (scipy) loads only when characterize runs, not for --help
    from sim.catheter.characterization import CharacterizationDataError, characterize, parse_loading_csv

    text, source = _read_data(args.data)
    try:
        data = parse_loading_csv(text)
        result = characterize(data, self_weight=args.self_weight)
    except CharacterizationDataError as exc:
        raise UserError(f"--data: {source}: {exc}") from None
    if args.plot:
        _plot(result, data, args.plot)
    if args.json:
        print(json.dumps(result.to_json()))
    else:
        _print_table(result)
    return 0


def _print_table(result) -> None:
    table = Table(title="Catheter characterization (k = F/delta, E = k L^3 / (3 I))", padding=(0, 1))
    for header in (
        "Case",
        "m (g)",
        "F (N)",
        "Load (mm)",
        "Unld (mm)",
        "k point (N/m)",
        "E point (MPa)",
        "Sim point (mm)",
        "Sim trend (mm)",
        "Error (% L)",
    ):
        table.add_column(header, justify="right")
    for c in result.cases:
        table.add_row(
            str(c.case),
            f"{c.weight_g:.2f}",
            f"{c.force_n:.3f}",
            f"{c.tip_loading_mm:.2f}",
            f"{c.tip_unloading_mm:.2f}",
            f"{c.k_point_n_per_m:.3f}",
            f"{c.E_point_pa / 1e6:.1f}",
            f"{c.sim_point_mm:.2f}",
            f"{c.sim_trend_mm:.2f}",
            f"{c.error_pct:.2f}",
        )
    console = Console()
    console.print(table)
    weight = "with" if result.self_weight else "without"
    console.print(
        f"trend: k = {result.k_trend_n_per_m:.4f} N/m (intercept {result.trend_intercept_n * 1e3:.2f} mN), "
        f"E = {result.E_trend_pa / 1e6:.1f} MPa; simulated {weight} self-weight"
    )


def _plot(result, data, path: str) -> None:
    try:
        import matplotlib  # optional extra: plot

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # optional extra: plot
    except ImportError:
        raise UserError("--plot: needs matplotlib: pip install 'telecath[plot]'") from None
    force = [c.force_n for c in result.cases]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(data.tip_loading_mm, force, "o-", label="loading (measured)")
    ax.plot(data.tip_unloading_mm, force, "s--", label="unloading (measured)")
    ax.plot([c.sim_point_mm for c in result.cases], force, "^:", label="rod model, point-based k")
    ax.plot([c.sim_trend_mm for c in result.cases], force, "v:", label="rod model, trend k")
    ax.set_xlabel("tip deflection (mm)")
    ax.set_ylabel("tip force (N)")
    ax.legend()
    ax.grid(True, alpha=0.3)
    try:
        fig.savefig(path, dpi=120, bbox_inches="tight")
    except OSError as exc:
        raise UserError(f"--plot: {path}: cannot write ({exc})") from None
    finally:
        plt.close(fig)
