"""``telecath replay FILE.mcap``: summarize a recording, re-publish it, or repair a killed one.

``--summary`` (default): per channel message count, rate, time span, first/last time and a
decoded sample, then the recorder's gap markers (silences of the control streams, sites'
liveliness tokens gone and back). ``--publish``: re-publish the recorded stream samples on their keys (under
``--session NEW`` if given) at the recorded timing divided by ``--speed``; refuses when a
site is alive in the target session unless ``--force`` (a replayed command could drive a
follower). ``--repair OUT.mcap``: rewrite a truncated file (killed recorder) as a finished one.
``--to-foxglove OUT.mcap``: a copy with the Foxglove channels (JSON mirrors, the 3D scene) derived from the
received bytes, for files recorded before they existed. ``--plot OUT.png``: joints, forces, RTT and modes
over time (matplotlib, the ``plot`` extra).
"""

from __future__ import annotations

import argparse
import json
import sys

from rich.console import Console
from rich.table import Table

from telecath.cli.record import require_endpoint, stop_on_signals
from telecath.core import keys
from telecath.core.errors import UserError
from telecath.core.units import parse_duration, parse_positive_float
from transport.session import add_transport_arguments, open_session, transport_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap|DIR", help="a recording from telecath record or an experiment: its "
                        "(first) file, which brings its later parts (run.part0002.mcap, ...), or the directory holding it")
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--summary", action="store_true", help="print what the file holds (default)")
    what.add_argument("--publish", action="store_true", help="re-publish the recorded samples over Zenoh")
    what.add_argument("--repair", metavar="OUT.mcap", help="write a finished copy of a truncated recording")
    what.add_argument("--to-foxglove", metavar="OUT.mcap",
                      help="write a copy with the Foxglove channels (JSON mirrors with schemas, 3D scene, transforms) "
                           "derived from the received bytes, e.g. of a file recorded before they existed")
    what.add_argument("--plot", metavar="OUT.png",
                      help="draw joints (commanded vs measured), forces, RTT and modes over time (needs matplotlib: "
                           "pip install 'telecath[plot]')")
    parser.add_argument("--speed", default="1", metavar="X", help="--publish: playback speed factor (default 1)")
    parser.add_argument("--session", metavar="NEW", help="--publish: publish under this session name instead")
    parser.add_argument("--force", action="store_true",
                        help="--publish even if sites are alive in the target session")
    parser.add_argument("--wait-subscribers", default="2s", metavar="DURATION",
                        help="--publish: wait up to this long for a subscriber before starting (default 2s)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    add_transport_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from telecath.observe.recording import Recording, repair, summarize  # start-up: mcap, not for --help

    Recording(args.file)  # a clear error for a missing file before anything else
    speed = parse_positive_float(args.speed, "--speed")
    if not args.publish and (args.session or args.speed != "1" or args.force):
        raise UserError("--speed, --session and --force only apply with --publish")
    if args.to_foxglove:
        return _to_foxglove(args)
    if args.plot:
        return _plot(args)
    if args.repair:
        summary = repair(args.file, args.repair)
        _print_summary(summary, args.json, header=f"repaired {args.file} -> {args.repair}")
        return 0
    if args.publish:
        return _publish(args, speed)
    _print_summary(summarize(args.file), args.json)
    return 0


def _print_summary(summary: dict, as_json: bool, header: str | None = None) -> None:
    if as_json:
        print(json.dumps(summary))
        return
    console = Console()
    if not console.is_terminal:
        console = Console(width=max(console.width, 132))
    if header:
        console.print(header)
    state = "complete" if summary["complete"] else ("truncated (recorder killed?)" if summary["truncated"]
                                                    else "no footer")
    rec = summary["recording"]
    session = rec.get("session", "?")
    console.print(f"[bold]{summary['path']}[/]  session {session}  {state}  "
                  f"{summary['messages']} messages over {summary['span_s']:.3f} s  "
                  f"({summary['first'] or '-'} .. {summary['last'] or '-'})", highlight=False)
    table = Table(expand=False)
    for column in ("channel", "kind", "encoding", "count", "rate Hz", "span s", "first (UTC)", "last (UTC)"):
        table.add_column(column, justify="right" if column in ("count", "rate Hz", "span s") else "left",
                         no_wrap=True)
    prefix = f"telecath/{session}/"
    for topic, ch in summary["channels"].items():
        table.add_row(topic.removeprefix(prefix), ch["kind"], ch["message_encoding"], str(ch["count"]),
                      "-" if ch["rate_hz"] is None else f"{ch['rate_hz']:.1f}", f"{ch['span_s']:.3f}",
                      ch["first"][11:26], ch["last"][11:26])
    console.print(table)
    for topic, ch in summary["channels"].items():
        sample = json.dumps(ch["sample"]) if ch["sample"] is not None else "(not decodable)"
        console.print(f"[dim]{topic.removeprefix(prefix)}[/] {sample[:200]}", highlight=False, soft_wrap=True)
    gaps = summary.get("gaps", [])
    console.print(f"{len(gaps)} gap{'' if len(gaps) == 1 else 's'} marked by the recorder"
                  + (":" if gaps else ""), highlight=False)
    for gap in gaps:
        console.print(f"  gap {gap['start'][11:26]} .. {gap['end'][11:26]} UTC  {gap['duration_s']:.3f} s  "
                      f"{_gap_reason(gap)}", highlight=False, soft_wrap=True)


def _to_foxglove(args: argparse.Namespace) -> int:
    from pathlib import Path

    from telecath.observe.recording import convert_for_foxglove

    out = Path(args.to_foxglove)
    if out.suffix != ".mcap":
        raise UserError(f"--to-foxglove: expected an OUT.mcap path, got {args.to_foxglove!r}")
    if out.exists() and out.resolve() != Path(args.file).resolve():
        raise UserError(f"--to-foxglove: {out} already exists (choose another file)")
    summary = convert_for_foxglove(args.file, out)
    _print_summary(summary, args.json, header=f"converted {args.file} -> {out} (Foxglove channels added)")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from telecath.observe.view_plot import plot_recording

    result = plot_recording(args.file, args.plot)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {result['path']}: {', '.join(result['panels'])}", file=sys.stderr)
    return 0


def _gap_reason(gap: dict) -> str:
    if gap.get("reason") == "liveliness":
        return f"liveliness: the {gap.get('site', '?')} site's token was gone"
    if gap.get("reason") == "silence":
        streams = "/".join(gap.get("streams", ())) or "control streams"
        dropped = " (the recorder was dropping samples)" if gap.get("recorder_dropped") else ""
        return f"silence: nothing heard on {streams}{dropped}"
    return str(gap.get("reason", "?"))


def _publish(args: argparse.Namespace, speed: float) -> int:
    # start-up: rich.progress only for --publish; mcap (recording) not for --help
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from telecath.observe.recording import live_sites, publish_recording, summarize

    wait_s = parse_duration(args.wait_subscribers, "--wait-subscribers")
    summary = summarize(args.file)
    recorded_session = summary["recording"].get("session")
    target = keys.check_session_name(args.session) if args.session else recorded_session
    if not target:
        raise UserError(f"{args.file}: no recorded session name; give --session NEW")
    transport = require_endpoint(transport_from_args(args), "replay --publish")
    _require_master_identity(transport, target)
    z = open_session(transport)
    try:
        alive = live_sites(z, target)
        if alive and not args.force:
            raise UserError(f"session {target!r} has running sites ({', '.join(alive)}): replaying could drive "
                            "them; use --session NEW for a fresh session, or --force")
        columns = (TextColumn(f"replay → telecath/{target}  x{speed:g}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn())
        with stop_on_signals() as stop, Progress(*columns, console=_stderr_console()) as progress:
            task = progress.add_task("replay", total=None)
            result = publish_recording(z, args.file, target_session=target if target != recorded_session else None,
                                       speed=speed, stop=stop, wait_for_subscribers_s=wait_s,
                                       on_progress=lambda done, total: progress.update(task, completed=done,
                                                                                       total=total))
            progress.update(task, completed=result["published"], total=result["total"])
    finally:
        z.close()
    result["target_session"] = target
    print(f"published {result['published']}/{result['total']} messages in {result['wall_s']:.2f} s"
          + (" (stopped)" if result["stopped"] else ""), file=sys.stderr)
    if args.json:
        print(json.dumps(result))
    return 130 if result["stopped"] else 0


def _require_master_identity(transport, target: str) -> None:
    """With a deployment's certificate (``--config``), only the master identity of the target session
    may publish the master's streams (the router drops anyone else's without a word): say so first."""
    from transport.deployment.tls_files import config_identity

    identity = config_identity(transport.config_file) if transport.config_file else None
    if identity is not None and identity != f"master.{target}":
        raise UserError(f"replay --publish: --config presents {identity!r}, but the deployment's router lets only "
                        f"master.{target} publish in session {target!r} (use that identity's config)")


def _stderr_console():
    return Console(stderr=True)
