"""``telecath demo``: both sites simulated on this machine, as two OS processes talking
Zenoh over tcp on 127.0.0.1 (free ports), with impairment injected and the link measured.

The demo process itself only orchestrates: it starts the follower (listening) and the
master (connecting), observes both through their status queryables (read-only),
injects process faults (``--fault kill-master@3s``), and merges their summaries.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import signal
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec
from rich.console import Console
from rich.table import Table

from sim.scripted import MOTIONS, motion_by_name
from telecath.cli.loop_flags import add_demo_loop_arguments, demo_loop_argv
from telecath.cli.site import add_control_arguments, check_tracker_flags, control_argv
from telecath.core.errors import UserError
from telecath.core.status import (AnyStatus, FollowerStatus, FollowerSummary, LoopStatus, MasterStatus, MasterSummary,
                                  RttStatus, load_summary)
from telecath.core.units import parse_duration
from telecath.cli.view import parse_port
from telecath.experiments.supervisor import SITE_COMMAND, SiteChild, SitePair
from telecath.observe.observer import Observer
from transport.flags import (
    add_impairment_arguments,
    add_rate_argument,
    add_session_argument,
    impairment_argv,
    profile_from_args,
    rate_from_args,
    session_from_args,
)
from transport.ports import free_tcp_port

FAULT_KINDS = ("kill-master", "kill-follower", "freeze-master", "stop-tracker")
_FAULT = re.compile(r"^(?P<kind>[a-z-]+)@(?P<at>.+)$")


@dataclass(frozen=True)
class Fault:
    kind: str
    at_s: float


def parse_fault(text: str) -> Fault:
    match = _FAULT.match(text.strip())
    if not match or match.group("kind") not in FAULT_KINDS:
        raise UserError(f"--fault: expected KIND@TIME with KIND one of {', '.join(FAULT_KINDS)}, e.g. "
                        f"kill-master@3s; got {text!r}")
    return Fault(match.group("kind"), parse_duration(match.group("at"), "--fault"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_argument(parser)
    parser.add_argument("--duration", metavar="SECONDS",
                        help="how long the master runs (default 10 s; the operator script's own length if it has one)")
    parser.add_argument("--headless", action="store_true", help="no live view; progress on stderr")
    parser.add_argument("--dashboard", action="store_true",
                        help="full-screen dashboard (alternate screen); without it the same view is drawn inline")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object, the last stdout line")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND@TIME",
                        help=f"inject a process fault: {', '.join(FAULT_KINDS)} (e.g. kill-master@3s)")
    parser.add_argument("--operator", default="sweep", choices=sorted(MOTIONS), help="scripted operator (default sweep)")
    parser.add_argument("--rate-limit", action="store_true",
                        help="the master limits its setpoints' rate to the follower's speed limits (telecath master "
                             "--rate-limit), with either --boards")
    parser.add_argument("--watchdog", default="100ms", metavar="DURATION", help="follower watchdog (default 100ms)")
    parser.add_argument("--stroke-mm", metavar="MM", help="follower feeder cart stroke (default 102.8 mm)")
    parser.add_argument("--port", type=int, help="follower listen port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--keep-logs", metavar="DIR", help="keep the sites' logs and summaries in DIR")
    parser.add_argument("--boards", choices=("sim", "emulated"), default="sim",
                        help="sim: each site simulates its device in-process; emulated: both sites drive emulated "
                             "boards over pseudo-terminals through the serial drivers (docs/serial.md) (default sim)")
    parser.add_argument("--view", action="store_true",
                        help="serve the run to Foxglove beside it (telecath view) on ws://127.0.0.1:--view-port")
    parser.add_argument("--view-port", default="8765", metavar="PORT", help="--view: its WebSocket port (default 8765)")
    parser.add_argument("--secure", action="store_true",
                        help="run the sites through a local router over mutual TLS with access control, with a "
                             "fresh deployment (telecath deploy init) in the log directory (docs/deployment.md)")
    parser.add_argument("--wall", choices=("vessel",),
                        help="vessel: the follower's live catheter meets a vessel's end wall (introducer friction, the "
                             "load cell at the feeder); the summary shows the contact (default: free space)")
    parser.add_argument("--wall-stiffness", metavar="N/M", help="--wall: its stiffness, 100 to 2000 N/m (default 1000)")
    parser.add_argument("--wall-position", metavar="MM", help="--wall: the wall's follower T (default 10 mm)")
    add_rate_argument(parser)
    add_demo_loop_arguments(parser)
    add_control_arguments(parser)
    add_impairment_arguments(parser)


def run(args: argparse.Namespace) -> int:
    session = session_from_args(args)
    duration = parse_duration(args.duration or str(motion_by_name(args.operator).duration_s or 10), "--duration")
    if duration <= 0:
        raise UserError("--duration: must be > 0")
    rate = rate_from_args(args)
    loop_argv = demo_loop_argv(args, rate)
    profile = profile_from_args(args)  # validates impairment flags before anything starts
    if parse_duration(args.watchdog, "--watchdog") <= 0:
        raise UserError("--watchdog: must be > 0")
    faults = sorted((parse_fault(f) for f in args.fault), key=lambda f: f.at_s)
    for fault in faults:
        if fault.at_s >= duration:
            raise UserError(f"--fault: {fault.kind}@{fault.at_s:g}s is not before the end (--duration {duration:g}s)")
    wall_argv = _wall_argv(args)
    check_tracker_flags(args)  # --control and the tracker flags, checked before a site starts
    if any(f.kind == "stop-tracker" for f in faults) and args.control != "closed":
        raise UserError("--fault stop-tracker: needs --control closed (the tracker runs only then)")
    port = args.port or free_tcp_port()
    if not 0 < port < 65536:
        raise UserError(f"--port: {port} is not a TCP port")
    endpoint = f"tcp/127.0.0.1:{port}"
    view_port = parse_port(args.view_port, "--view-port") if args.view else None
    log_dir = Path(args.keep_logs) if args.keep_logs else Path(tempfile.mkdtemp(prefix="telecath-demo-"))
    log_dir.mkdir(parents=True, exist_ok=True)

    shared = ["--session", session, "--rate", str(rate), *impairment_argv(args)]
    observer = view = None
    t_fault: dict[str, float] = {}
    last_status: dict = {}
    contact = _ContactSamples() if args.wall else None
    # start-up: the deployment (cryptography) loads only for --secure
    secure = _secure_loopback(log_dir, session, port) if args.secure else None
    endpoint = secure.endpoint if secure is not None else endpoint
    boards = _EmulatedBoards(log_dir, args) if args.boards == "emulated" else None
    with boards or contextlib.nullcontext(), secure or contextlib.nullcontext(), SitePair(log_dir, shared, endpoint,
                                                      links=secure.site_links() if secure else None) as sites:
        try:
            sites.start_follower("--watchdog", args.watchdog, "--summary", str(log_dir / "follower.json"),
                                 *(["--stroke-mm", args.stroke_mm] if args.stroke_mm else []), *loop_argv["follower"],
                                 *wall_argv, *control_argv(args, "follower"),
                                 *(boards.site_flags("follower") if boards else []))
            sites.start_master("--duration", str(duration), "--operator", args.operator,
                               "--summary", str(log_dir / "master.json"), *loop_argv["master"],
                               *(["--rate-limit"] if args.rate_limit else []),
                               *control_argv(args, "master"),
                               *(boards.site_flags("master") if boards else []))
            if view_port is not None:
                view = _start_view(session, view_port, log_dir, ["--config", str(secure.config("observer"))]
                                   if secure is not None else ["--connect", endpoint])
            observer = Observer(session, endpoint, transport=secure.observer_transport() if secure else None,
                                query_timeout_s=0.3)
            _watch(args, sites, observer, faults, t_fault, duration, contact)
        finally:
            last_status = observer.latest if observer else {}
            loops = {name: (child.ready_event() or {}).get("loop") if child is not None else None
                     for name, child in (("master", sites.master), ("follower", sites.follower))}
            if observer is not None:
                observer.close()
            if view is not None:
                view.stop()
    summary = _summarize(log_dir, last_status, t_fault, duration, profile.to_dict(), session, endpoint)
    for name, loop in loops.items():
        summary["sites"][name]["loop_tuning"] = loop
    if contact is not None:
        summary["contact"] = contact.summary(log_dir, last_status)
    if secure is not None:  # certificate common name -> links it opened to the router
        summary["identities"] = secure.router.connected()
    if not args.json:
        _print_human(summary)
    else:
        print(json.dumps(summary))
    return 0


class _EmulatedBoards:
    """``--boards emulated``: ``telecath board-emulator`` for each site behind a pty in the log folder."""

    def __init__(self, log_dir: Path, args: argparse.Namespace):
        self.log_dir = log_dir
        self.ports = {board: str(log_dir / f"{board}.tty") for board in ("follower", "master")}
        # the sites' --rt-priority: a real board's timer is never descheduled, an emulator's process is
        rt = ["--rt-priority", str(args.rt_priority)] if args.rt_priority is not None else []
        self.extra = {"follower": [*(["--stroke-mm", args.stroke_mm] if args.stroke_mm else []), *rt],
                      "master": ["--operator", args.operator, *rt]}
        self.children: list[SiteChild] = []

    def site_flags(self, site: str) -> list[str]:
        return [f"--{site}-device", f"serial:{self.ports[site]}"]

    def __enter__(self) -> "_EmulatedBoards":
        for board, port in self.ports.items():
            child = SiteChild(f"{board}-board", [*SITE_COMMAND, "board-emulator", "--board", board, "--port", port,
                                                 *self.extra[board]], self.log_dir)
            self.children.append(child)
            child.wait_ready(30.0)
        return self

    def __exit__(self, *exc) -> None:
        for child in self.children:
            child.stop()


def _wall_argv(args: argparse.Namespace) -> list[str]:
    """The follower's wall flags (``--wall vessel``); UserError for wall flags that cannot apply."""
    if args.wall is None:
        if args.wall_stiffness or args.wall_position:
            raise UserError(f"{'--wall-stiffness' if args.wall_stiffness else '--wall-position'}: needs --wall vessel")
        return []
    if args.boards == "emulated":
        raise UserError("--wall vessel: the vessel meets the simulated mechanism; not with --boards emulated")
    return ["--wall", args.wall, *(["--wall-stiffness", args.wall_stiffness] if args.wall_stiffness else []),
            *(["--wall-position", args.wall_position] if args.wall_position else [])]


class _ContactSamples:
    """``--wall vessel``: the force at the feeder the follower's load cell senses against the force the
    master feels, sampled from the sites' status as the demo polls it (a few Hz); the sample with the
    largest sensed insertion force is kept."""

    def __init__(self):
        self.samples = 0
        self.at_peak: dict | None = None

    def observe(self, latest: dict[str, AnyStatus]) -> None:
        follower, master = latest.get("follower"), latest.get("master")
        if follower is None or follower.force is None:
            return
        self.samples += 1
        sensed = follower.force.T_n
        if self.at_peak is None or abs(sensed) > abs(self.at_peak["sensed_n"]):
            felt = master.force.T_n if master is not None and master.force is not None else None
            tip = follower.tip
            self.at_peak = {"t": round(follower.t, 3), "sensed_n": sensed, "felt_n": felt,
                            "tip_contact_force_n": tip.contact_force_n if tip is not None else None}

    def summary(self, log_dir: Path, last_status: dict[str, AnyStatus]) -> dict:
        follower = load_summary(log_dir / "follower.json", FollowerSummary) or last_status.get("follower")
        master = load_summary(log_dir / "master.json", MasterSummary) or last_status.get("master")
        catheter = follower.catheter if isinstance(follower, FollowerSummary) and follower.catheter else {}
        tip = follower.tip if follower is not None else None
        return msgspec.to_builtins({
            "feeder_at_peak": self.at_peak, "status_samples": self.samples,
            "feeder_final": {"sensed_n": follower.force.T_n if follower is not None and follower.force else None,
                             "felt_n": master.force.T_n if master is not None and master.force else None},
            "tip_contact_force_peak_n": catheter.get("contact_force_peak_n"),
            "tip_source": tip.source if tip is not None else None,
            "rod_fallbacks": tip.fallbacks if tip is not None else None,
            "rod_realtime_factor": tip.rod_realtime_factor if tip is not None else None,
            "rod_error": tip.rod_error if tip is not None else None,
        })


def _watch(args: argparse.Namespace, sites: SitePair, observer, faults: list[Fault], t_fault: dict[str, float],
           duration: float, contact: _ContactSamples | None = None) -> None:
    """Inject the faults on time and show progress until the master's run is over."""
    master = sites.master
    t_start = time.monotonic()
    runner = None
    if not args.headless:
        # start-up: the live view (the dashboard, rich.live and panels) loads only without --headless
        from telecath.observe.dashboard import DashboardModel, DashboardRunner

        model = DashboardModel(observer.session, t_start, title="telecath demo")
        runner = DashboardRunner(observer, model, refresh_hz=4.0, screen=args.dashboard)
        runner.start()
    pending = list(faults)
    next_progress = 0.0
    try:
        while True:
            elapsed = time.monotonic() - t_start
            master_done = master.proc.poll() is not None or "freeze-master" in t_fault
            if elapsed >= duration and master_done:
                break
            while pending and elapsed >= pending[0].at_s:
                fault = pending.pop(0)
                t_fault[fault.kind] = _inject(fault, sites)
            sites.check_running(frozenset(k.split("-")[1] for k in t_fault if k.startswith("kill")))
            if elapsed > duration + 15:
                raise UserError("master site did not finish in time")
            if runner is not None:
                with runner.lock:
                    model.progress = (min(elapsed, duration), duration)
            elif elapsed >= next_progress:
                next_progress += 1.0
                observer.poll()
                _progress(observer.latest, elapsed, duration)
            if contact is not None:
                if runner is None:
                    observer.poll()  # the live view polls on its own thread
                contact.observe(observer.latest)
            observer.wait_next(0.05 if pending else 0.25)
    finally:
        if runner is not None:
            runner.stop()
    observer.poll()
    if "freeze-master" in t_fault and master.proc.poll() is None:
        master.proc.kill()  # a frozen process cannot write its summary; its last status stands in
    if master.proc.poll() is None:
        master.proc.wait(timeout=15)


def _start_view(session: str, port: int, log_dir: Path, link: list[str]) -> SiteChild:
    """``telecath view`` beside the sites (its stderr in the log directory); stopped with them."""
    view = SiteChild("view", [*SITE_COMMAND, "view", "--session", session, "--port", str(port), *link], log_dir)
    print(f"Foxglove: open ws://127.0.0.1:{port} (layout deploy/foxglove/telecath.json)", file=sys.stderr, flush=True)
    return view


def _inject(fault: Fault, sites: SitePair) -> float:
    target = sites.master if fault.kind.endswith("master") else sites.follower
    t = time.monotonic()
    if fault.kind == "stop-tracker":  # the follower's tracker goes silent (telecath/cli/site.py)
        sites.follower.proc.send_signal(signal.SIGUSR1)
    elif fault.kind.startswith("kill"):
        target.proc.send_signal(signal.SIGKILL)
    else:
        target.proc.send_signal(signal.SIGSTOP)
    return t


def _progress(latest: dict[str, AnyStatus], elapsed: float, duration: float) -> None:
    follower, master = latest.get("follower"), latest.get("master")
    rtt = master.rtt_ms.p50 if master is not None else None
    print(f"[{elapsed:5.1f}/{duration:g} s] follower {follower.mode if follower else '?'}, "
          f"RTT p50 {rtt if rtt is not None else '-'} ms", file=sys.stderr, flush=True)


def _site_block(s: MasterStatus | FollowerStatus | None) -> dict:
    loop = s.loop if s is not None else LoopStatus()
    return {
        "loop_hz": loop.loop_hz if s is not None else None,
        "period_jitter_p50_us": loop.period_jitter_p50_us,
        "period_jitter_p99_us": loop.period_jitter_p99_us,
        "period_jitter_max_us": loop.period_jitter_max_us,
        "overruns": loop.overruns if s is not None else None,
        "mode": s.mode if s is not None else None,
        "final": "summary" if isinstance(s, (MasterSummary, FollowerSummary)) else (
            "status" if s is not None else "missing"),
    }


def _hold_latency_ms(follower: FollowerSummary | None, t_fault: dict) -> float | None:
    """From a kill or freeze of the master (or the tracker's stop) to the follower's next HOLD (ms), if both
    happened."""
    t_kill = t_fault.get("kill-master") or t_fault.get("freeze-master") or t_fault.get("stop-tracker")
    if t_kill is None or follower is None:
        return None
    tracker_only = "stop-tracker" in t_fault and t_kill == t_fault["stop-tracker"]  # its HOLD is tracker_lost
    after = [e.t for e in follower.hold_events if e.t >= t_kill and (not tracker_only or e.reason == "tracker_lost")]
    return round((after[0] - t_kill) * 1e3, 2) if after else None


def _summarize(log_dir: Path, last_status: dict[str, AnyStatus], t_fault: dict, duration: float, impairment: dict,
               session: str, endpoint: str) -> dict:
    """The demo's JSON summary from the sites' typed summaries (their last status if a site left none)."""
    master = load_summary(log_dir / "master.json", MasterSummary) or last_status.get("master")
    follower = load_summary(log_dir / "follower.json", FollowerSummary) or last_status.get("follower")
    m_link = master.link if master is not None else {}
    f_link = follower.link if follower is not None else {}
    f_summary = follower if isinstance(follower, FollowerSummary) else None
    dropped: dict[str, int] = {}
    if follower is not None:
        dropped = {**follower.dropped}
        for reason, n in follower.link_dropped.items():
            dropped[reason] = dropped.get(reason, 0) + n
    for reason, n in (master.link_dropped if master is not None else {}).items():
        dropped[f"master:{reason}"] = dropped.get(f"master:{reason}", 0) + n
    command, feedback = f_link.get("master/command"), m_link.get("follower/feedback")
    return msgspec.to_builtins({
        "session": session,
        "endpoint": endpoint,
        "duration_s": duration,
        "impairment": impairment,
        "faults": {k: True for k in t_fault},
        "sites": {"master": _site_block(master), "follower": _site_block(follower)},
        "link": {
            "rtt_ms": master.rtt_ms if master is not None else RttStatus(),
            "rtt_ms_follower": follower.rtt_ms if follower is not None else None,
            "loss": {"master_to_follower": command.loss if command else None,
                     "follower_to_master": feedback.loss if feedback else None},
            "jitter_ms": {"master_to_follower": command.jitter_ms if command else None,
                          "follower_to_master": feedback.jitter_ms if feedback else None},
            "streams": {"master": m_link, "follower": f_link},
        },
        "tracking_error_rms": follower.tracking_error_rms if follower is not None else None,
        "feeder": f_summary.feeder_totals if f_summary is not None else None,
        "commands_accepted": follower.accepted if follower is not None else None,
        "follower_mode": follower.mode if follower is not None else None,
        "follower_measured": follower.measured if follower is not None else None,
        "master_setpoint": master.setpoint if master is not None else None,
        "hold_events": f_summary.hold_events if f_summary is not None else [],
        "hold_latency_ms": _hold_latency_ms(f_summary, t_fault),
        "max_move_in_hold": f_summary.max_move_in_hold if f_summary is not None else None,
        "dropped": dropped,
        "control": _control_block(follower),
        "serial": {name: s.device_link for name, s in (("master", master), ("follower", follower))
                   if s is not None and s.device_link is not None},
        "logs": str(log_dir),
    })


def _control_block(follower: FollowerStatus | None) -> dict:
    """The follower's control mode and, closed loop, its tracker's health and the controller's fallbacks."""
    if follower is None:
        return {"mode": None}
    block: dict = {"mode": follower.control}
    if follower.tracker is not None:
        block["tracker"] = follower.tracker
    if follower.tip_control is not None:
        block["tip_control"] = follower.tip_control
    return block


def _control_row(control: dict) -> str:
    tracker, tip = control.get("tracker"), control.get("tip_control")
    if tracker is None or tip is None:
        return str(control["mode"])
    return (f"{control['mode']} ({tip['state']}): tracker {tracker['source']} {tracker['measured_rate_hz']:g} Hz, "
            f"last sample {tracker['age_ms']} ms old, {tracker['dropped']} of {tracker['samples']} lost; "
            f"{tip['fallbacks']} open-loop fallbacks, {tip['tracker_lost']} tracker_lost HOLDs; "
            f"|target - tracked tip| {_cm(tip['error_cm'])}")


def _cm(value: float | None) -> str:
    return "- (no fresh sample)" if value is None else f"{value:.3f} cm"


def _newtons(value) -> str:
    return "-" if value is None else f"{value:.3f} N"


def _secure_loopback(log_dir: Path, session: str, port: int):
    from transport.deployment.local_router import SecureLoopback

    return SecureLoopback(log_dir / "deployment", session, port)


def _print_human(summary: dict) -> None:
    console = Console()
    table = Table(title=f"telecath demo — session {summary['session']}", show_header=True)
    table.add_column("what")
    table.add_column("value")
    for site in ("master", "follower"):
        s = summary["sites"][site]
        table.add_row(f"{site} loop", f"{s['loop_hz']} Hz, period jitter p99 {s['period_jitter_p99_us']} µs")
    rtt = summary["link"]["rtt_ms"]
    table.add_row("RTT", f"p50 {rtt.get('p50')} ms, p95 {rtt.get('p95')} ms, max {rtt.get('max')} ms")
    loss = summary["link"]["loss"]
    table.add_row("loss", f"m→f {loss['master_to_follower']}, f→m {loss['follower_to_master']}")
    table.add_row("tracking error RMS", json.dumps(summary["tracking_error_rms"]))
    feeder = summary.get("feeder")
    if feeder:
        table.add_row("feeder", f"{feeder['strokes']} strokes, {feeder['regrips']} re-grips, grippers closed ≥ "
                                f"{feeder['min_grippers_closed']}, strain ≤ {feeder['max_shaft_strain_mm']} mm, "
                                f"desync ≤ {feeder['max_rotation_desync_deg']}°, faults {len(feeder['faults'])}")
    mode = str(summary["follower_mode"])
    if mode == "HOLD" and summary["hold_events"]:
        reason = summary["hold_events"][-1]["reason"]
        mode += f" ({reason}{': the master finished' if reason == 'master_gone' and not summary['faults'] else ''})"
    table.add_row("follower mode", mode)
    table.add_row("control", _control_row(summary["control"]))
    if summary["hold_latency_ms"] is not None:
        table.add_row("HOLD latency", f"{summary['hold_latency_ms']} ms after the fault")
    table.add_row("dropped", json.dumps(summary["dropped"]) or "none")
    contact = summary.get("contact")
    if contact:
        peak, final = contact["feeder_at_peak"] or {}, contact["feeder_final"]
        table.add_row("contact: feeder force", f"sensed {_newtons(peak.get('sensed_n'))} / felt "
                      f"{_newtons(peak.get('felt_n'))} at the largest sensed (of {contact['status_samples']} "
                      f"samples); at the end sensed {_newtons(final['sensed_n'])} / felt {_newtons(final['felt_n'])}")
        table.add_row("contact: tip", f"wall force peak {_newtons(contact['tip_contact_force_peak_n'])}, model "
                      f"{contact['tip_source']} ({contact['rod_fallbacks']} fallbacks to the tip map, real-time "
                      f"factor {contact['rod_realtime_factor']}{', ' + contact['rod_error'] if contact['rod_error'] else ''})")
    if "identities" in summary:
        table.add_row("secure link", f"mutual TLS + ACL via {summary['endpoint']}; connected: "
                                     + (", ".join(summary["identities"]) or "nobody"))
    console.print(table)


__all__ = ["run", "add_arguments", "parse_fault"]
