#!/usr/bin/env python3
"""Latency benchmark of the teleoperation link (issue 2, item 10). Not a test: it measures.

In one run, each for ``--seconds`` (default 10) at 1 kHz, on 127.0.0.1:

(a) bare Zenoh ping-pong RTT: a pinger process puts an 8-byte sequence number (padded to
    the size of an encoded MasterCommand) every 1 ms tick; an echo process puts it back
    from its subscriber callback. Same QoS as the stack's control streams (express,
    REAL_TIME, CongestionControl.DROP, BEST_EFFORT).
(b) stack message-path RTT: the pinger sends real ``MasterCommand``s through
    ``SiteLink.publisher("command")``; the echo process receives them through a real
    ``SiteLink`` subscription (zero impairment: ImpairedInlet -> decode -> StreamStats),
    validates each with ``CommandGate.check``, hands it to a mailbox deque and
    echoes a ``Feedback`` (command_seq = the command's seq) from the callback, without
    waiting for a control tick; the pinger receives it through its own SiteLink
    subscription. RTT = handler time of the feedback - time before building the command.
(c) control latency: ``telecath follower --record-apply`` and ``telecath master
    --operator steps --record-steps``, both loops at 1 kHz. For every handle step (after
    the first second of engagement): time until the follower applies a command with
    seq >= the step's, and until the master receives feedback with command_seq >= it.

Pinger and echoer run in two separate processes (multiprocessing 'spawn'), each opening
its own Zenoh session (explicit tcp/127.0.0.1 endpoints, no multicast scouting). (a) and
(b) share that pair of processes and sessions and alternate in blocks of ``--block``
(default 1 s) until each has had ``--seconds``: the machine's load drifts over tens of
seconds (bare medians of separate runs differ by ~0.1 ms), and interleaving lets that
drift hit both alike, so the ratio (b)/(a) compares like with like. time.monotonic() is system-wide on Linux, so the site processes' times of (c)
are comparable with each other.

Also measured, in this process with no Zenoh: the CPU cost of the stack's per-message
work (encode, decode, stats, validation) -- what (b) adds on top of (a) per round trip.

Prints a table, then as the LAST stdout line one JSON object. Progress goes to stderr.

    python benchmarks/latency.py               # full run, ~40 s
    python benchmarks/latency.py --quick       # 2 s per part (smoke run)
    python benchmarks/latency.py --only ab --switch-interval 0.0005  # investigate
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import queue
import secrets
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from bisect import bisect_left
from collections import deque
from pathlib import Path

import msgspec

PERIOD_S = 1e-3  # one ping per 1 ms tick (1 kHz), and the control period of (c)
WARMUP_S = 1.0  # after the first reply, before measuring (routes, caches, allocator)
FIRST_REPLY_TIMEOUT_S = 15.0
STRAGGLER_WAIT_S = 0.25
CONTROL_SKIP_S = 1.0  # (c): skip steps in the first second after engaging
MAILBOX_SIZE = 256  # as follower_site.site.MAILBOX_SIZE


def log(message: str) -> None:
    print(f"[latency {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def summarize_ms(values_s) -> dict:
    """median/p90/p99/max (ms) of samples given in seconds."""
    import numpy as np

    data = np.asarray(list(values_s), dtype=float)
    if data.size == 0:
        return {"median": None, "p90": None, "p99": None, "max": None, "mean": None, "n": 0}
    med, p90, p99 = np.percentile(data, [50, 90, 99])
    return {
        "median": round(float(med) * 1e3, 4),
        "p90": round(float(p90) * 1e3, 4),
        "p99": round(float(p99) * 1e3, 4),
        "max": round(float(data.max()) * 1e3, 4),
        "mean": round(float(data.mean()) * 1e3, 4),
        "n": int(data.size),
    }


# =============================================================================== children
# Everything below that touches Zenoh runs only in spawned child processes.

def _control_qos_kwargs() -> dict:
    from transport.link import CONTROL

    return dict(congestion_control=CONTROL.congestion, priority=CONTROL.priority, express=CONTROL.express,
                reliability=CONTROL.reliability)


def _bare_pad() -> bytes:
    """Padding so the bare ping is as large as an encoded MasterCommand of part (b)."""
    from telecath.core.joints import Joints
    from telecath.core.messages import MasterCommand, encode

    size = len(encode(MasterCommand(session_id=secrets.token_hex(8), seq=10**6, t_send=time.monotonic(),
                                    setpoint=Joints.ZERO, velocity=Joints.ZERO, engaged=True, engage_epoch=1)))
    return b"\0" * max(0, size - 8)


def _child_setup(opts: dict) -> None:
    if opts.get("switch_interval"):
        sys.setswitchinterval(opts["switch_interval"])


# ------------------------------------------------------------------------------- echo side

def _echo_main(kinds: list[str], endpoint: str, name: str, opts: dict, ready, stop, results) -> None:
    """The echo process: one Zenoh session listening on ``endpoint``, an echo per kind."""
    try:
        _child_setup(opts)
        from transport.session import TransportConfig, open_session

        session = open_session(TransportConfig(listen=(endpoint,)))
        try:
            finishers = {kind: _ECHO_SETUP[kind](session, name) for kind in kinds}
            ready.set()
            stop.wait()
            reports = {kind: finish() for kind, finish in finishers.items()}
        finally:
            session.close()
        results.put(("echo", reports))
    except BaseException as exc:  # report, never hang the parent
        results.put(("echo", {"error": repr(exc)}))
        raise


def _echo_bare(session, name: str):
    """(a): put the ping's payload straight back from the subscriber callback."""
    pong = session.declare_publisher(f"bench/{name}/pong", **_control_qos_kwargs())
    count = [0]
    clock, unpack_from = time.monotonic, struct.unpack_from
    forward, hold = [], []

    def on_ping(sample) -> None:
        t_in = clock()
        pong.put(sample.payload)
        t_out = clock()
        count[0] += 1
        forward.append(t_in - unpack_from("<Qd", sample.payload.to_bytes())[1])  # after the echo: off the path
        hold.append(t_out - t_in)

    sub = session.declare_subscriber(f"bench/{name}/ping", on_ping)

    def finish() -> dict:
        sub.undeclare()
        pong.undeclare()
        return {"echoed": count[0], "one_way_ms": summarize_ms(forward[1000:]),
                "echo_callback_ms": summarize_ms(hold[1000:])}

    return finish


def _echo_stack(session, name: str):
    """(b): a real SiteLink subscription, validation, hand-off, and a Feedback echo from the callback."""
    from follower_site.safety import CommandGate, SafetyConfig, Verdict
    from telecath.core.joints import Forces, Joints
    from telecath.core.messages import Feedback, Mode
    from transport.impairment import ImpairmentProfile
    from transport.link import SiteLink

    link = SiteLink(session, name, "follower", ImpairmentProfile())
    safety = CommandGate(SafetyConfig())
    mode = [Mode.IDLE]
    measured = Joints.ZERO
    no_force = Forces.ZERO
    mailbox: deque = deque()
    mailbox_lock = threading.Lock()
    feedback_pub = link.publisher("feedback")
    clock = time.monotonic
    counters = {"received": 0, "accepted": 0, "rejected": 0, "mailbox_full": 0, "fb_seq": 0}
    forward, hold = [], []

    def on_command(cmd, t_recv: float) -> None:
        t_in = clock()
        counters["received"] += 1
        verdict = safety.check(cmd, t_recv, measured, mode[0], lambda _sid: True)  # the validation
        if isinstance(verdict, Verdict):
            mode[0] = Mode.ENGAGED
            counters["accepted"] += 1
        else:
            counters["rejected"] += 1
        with mailbox_lock:  # hand-off to the site, as FollowerSite._on_command does
            if len(mailbox) >= MAILBOX_SIZE:
                counters["mailbox_full"] += 1
                mailbox.popleft()
            mailbox.append((cmd, t_recv))
        counters["fb_seq"] += 1
        feedback_pub.put(Feedback(
            session_id=cmd.session_id, seq=counters["fb_seq"], t_send=clock(), force=no_force,
            measured=measured, command_seq=cmd.seq, mode=mode[0], engage_epoch=safety.engage_epoch,
        ))
        t_out = clock()
        forward.append(t_in - cmd.t_send)  # send side + Zenoh + ImpairedInlet + decode + stats
        hold.append(t_out - t_in)  # validation + hand-off + build/encode/put the Feedback

    def bound_or_first(cmd) -> bool:
        return safety.bound_session is None or cmd.session_id == safety.bound_session

    link.subscribe("master", "command", on_command, stats_filter=bound_or_first)

    def finish() -> dict:
        link.close()
        return {
            "received": counters["received"],
            "accepted": counters["accepted"],
            "rejected": counters["rejected"],
            "rejected_by_reason": dict(safety.drops),
            "mailbox_full": counters["mailbox_full"],
            "one_way_ms": summarize_ms(forward[1000:]),
            "echo_callback_ms": summarize_ms(hold[1000:]),
            "link_dropped": link.drops.as_dict(),
            "command_stream": msgspec.to_builtins(link.stats_snapshot().get("master/command")),
        }

    return finish


_ECHO_SETUP = {"bare": _echo_bare, "stack": _echo_stack}


# ------------------------------------------------------------------------------- pinger side

def _ping_main(kinds: list[str], endpoint: str, name: str, opts: dict, results) -> None:
    """The pinger process: one Zenoh session connected to the echo's, the kinds interleaved in blocks."""
    try:
        _child_setup(opts)
        from transport.session import TransportConfig, open_session

        session = open_session(TransportConfig(connect=(endpoint,)))
        try:
            parts = {kind: _PING_SETUP[kind](session, name) for kind in kinds}
            try:
                loop_reports = _ping_loop({k: (p[0], p[1]) for k, p in parts.items()}, opts)
            finally:
                extras = {kind: p[2]() for kind, p in parts.items()}
            reports = {kind: {**loop_reports[kind], **extras[kind]} for kind in kinds}
        finally:
            session.close()
        results.put(("ping", reports))
    except BaseException as exc:
        results.put(("ping", {"error": repr(exc)}))
        raise


def _ping_bare(session, name: str):
    """(a): returns (send, replies, finish)."""
    pad = _bare_pad()[8:]  # the payload is <seq u64><t_send f64><pad>
    pack, unpack_from, clock = struct.pack, struct.unpack_from, time.monotonic
    recv_t: dict[int, float] = {}
    dups = [0]

    def on_pong(sample) -> None:
        seq = unpack_from("<Q", sample.payload.to_bytes())[0]
        t = clock()
        if seq in recv_t:
            dups[0] += 1
        else:
            recv_t[seq] = t

    ping = session.declare_publisher(f"bench/{name}/ping", **_control_qos_kwargs())
    sub = session.declare_subscriber(f"bench/{name}/pong", on_pong)

    def send(seq: int) -> float:
        t0 = clock()
        ping.put(pack("<Qd", seq, t0) + pad)
        return t0

    def finish() -> dict:
        sub.undeclare()
        ping.undeclare()
        return {"duplicates": dups[0], "payload_bytes": 16 + len(pad)}

    return send, recv_t, finish


def _ping_stack(session, name: str):
    """(b): MasterCommands out through SiteLink, Feedback back through a SiteLink subscription."""
    from telecath.core.joints import Joints
    from telecath.core.messages import MasterCommand
    from transport.impairment import ImpairmentProfile
    from transport.link import SiteLink

    link = SiteLink(session, name, "master", ImpairmentProfile())
    session_id = secrets.token_hex(8)
    zero = Joints.ZERO
    clock = time.monotonic
    recv_t: dict[int, float] = {}
    dups = [0]

    def on_feedback(fb, _t_recv: float) -> None:
        t = clock()  # after ImpairedInlet, decode and StreamStats: what the site's handler sees
        if fb.session_id != session_id:
            return
        if fb.command_seq in recv_t:
            dups[0] += 1
        else:
            recv_t[fb.command_seq] = t

    command_pub = link.publisher("command")
    link.subscribe("follower", "feedback", on_feedback, stats_filter=lambda m: m.session_id == session_id)

    def send(seq: int) -> float:
        t0 = clock()
        command_pub.put(MasterCommand(session_id=session_id, seq=seq, t_send=t0, setpoint=zero, velocity=zero,
                                      engaged=True, clutch=False, engage_epoch=1))
        return t0

    def finish() -> dict:
        report = {"duplicates": dups[0], "feedback_stream": msgspec.to_builtins(link.stats_snapshot().get("follower/feedback")),
                  "link_dropped": link.drops.as_dict()}
        link.close()
        return report

    return send, recv_t, finish


_PING_SETUP = {"bare": _ping_bare, "stack": _ping_stack}


def _ping_loop(parts: dict, opts: dict) -> dict:
    """One send per 1 ms tick against absolute deadlines, the kinds alternating in blocks.

    ``parts``: kind -> (send(seq) -> t_send, replies {seq: t_recv}). Warm-up (until every kind
    has a reply, then WARMUP_S) alternates kinds every tick; then each kind gets ``seconds``
    in blocks of about ``block_s``, interleaved (a b a b ...) so that slow changes of the
    machine's load hit every kind alike.
    """
    seconds = opts["seconds"]
    kinds = list(parts)
    blocks_per_kind = max(1, round(seconds / opts.get("block_s", 1.0)))
    block_s = seconds / blocks_per_kind
    total_s = seconds * len(kinds)
    clock, sleep = time.monotonic, time.sleep
    seq = {k: 0 for k in kinds}
    send_t: dict[str, dict[int, float]] = {k: {} for k in kinds}
    lateness: dict[str, list[float]] = {k: [] for k in kinds}
    skipped = {k: 0 for k in kinds}
    warmup_sent = {k: 0 for k in kinds}
    label = "+".join(kinds)
    start = clock()
    next_t = start
    warm_end = None
    measure_start = None
    next_progress = None
    tick = 0
    while True:
        now = clock()
        if now < next_t:
            sleep(next_t - now)
            now = clock()
        missed = 0
        if now > next_t + PERIOD_S:  # overran: skip missed ticks, do not burst
            missed = int((now - next_t) / PERIOD_S)
            next_t += missed * PERIOD_S
        if measure_start is None:
            kind = kinds[tick % len(kinds)]
            if warm_end is None:
                if all(parts[k][1] for k in kinds):
                    warm_end = now + WARMUP_S
                    log(f"({label}) routes up after {now - start:.2f} s; warming up {WARMUP_S:g} s")
                elif now - start > FIRST_REPLY_TIMEOUT_S:
                    silent = [k for k in kinds if not parts[k][1]]
                    raise RuntimeError(f"no reply to {silent} within {FIRST_REPLY_TIMEOUT_S:g} s")
            elif now >= warm_end:
                measure_start = now
                next_progress = now + 1.0
                log(f"({label}) measuring {seconds:g} s each, interleaved in blocks of {block_s:g} s")
        if measure_start is not None:
            elapsed = now - measure_start
            if elapsed >= total_s:
                break
            kind = kinds[int(elapsed / block_s) % len(kinds)]
            skipped[kind] += missed
        send, replies = parts[kind]
        seq[kind] += 1
        s = seq[kind]
        t0 = send(s)
        if measure_start is None:
            warmup_sent[kind] += 1
        else:
            send_t[kind][s] = t0
            lateness[kind].append(t0 - next_t)
            if now >= next_progress:
                next_progress += 1.0
                done = sum(1 for k in kinds for q in send_t[k] if q in parts[k][1])
                sent = sum(len(send_t[k]) for k in kinds)
                log(f"({label}) {now - measure_start:4.1f}/{total_s:g} s, block {kind}: {sent} sent, "
                    f"{done} replied so far")
        next_t += PERIOD_S
        tick += 1
    sleep(STRAGGLER_WAIT_S)
    reports = {}
    for k in kinds:
        replies = parts[k][1]
        rtts = [replies[q] - t for q, t in send_t[k].items() if q in replies]
        reports[k] = {
            "rtts_s": rtts,
            "sent": len(send_t[k]),
            "replied": len(rtts),
            "lost": len(send_t[k]) - len(rtts),
            "skipped_ticks": skipped[k],
            "send_lateness_ms": summarize_ms(lateness[k]),
            "warmup_sent": warmup_sent[k],
            "blocks": blocks_per_kind,
            "block_s": round(block_s, 4),
        }
    return reports


# =============================================================================== parent

def run_pingpong(kinds: list[str], args) -> dict:
    """(a) 'bare' and/or (b) 'stack': an echo process and a pinger process (spawned), kinds interleaved."""
    from transport.ports import free_tcp_port

    ctx = mp.get_context("spawn")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    name = f"latbench{os.getpid()}"
    opts = {"seconds": args.seconds, "switch_interval": args.switch_interval, "block_s": args.block}
    results = ctx.Queue()
    ready, stop = ctx.Event(), ctx.Event()
    echo = ctx.Process(target=_echo_main, args=(kinds, endpoint, name, opts, ready, stop, results),
                       name="latency-echo", daemon=True)
    echo.start()
    ping = None
    got: dict[str, dict] = {}
    try:
        if not ready.wait(20.0):
            raise RuntimeError("echo process not ready within 20 s")
        ping = ctx.Process(target=_ping_main, args=(kinds, endpoint, name, opts, results), name="latency-ping",
                           daemon=True)
        ping.start()
        deadline = time.monotonic() + FIRST_REPLY_TIMEOUT_S + WARMUP_S + args.seconds * len(kinds) + 30.0
        while "ping" not in got:
            try:
                role, report = results.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError("pinger gave no result in time") from None
            got[role] = report
            if role == "echo" and "error" in report:
                break
        stop.set()
        while "echo" not in got:
            try:
                role, report = results.get(timeout=15.0)
            except queue.Empty:
                raise RuntimeError("echo gave no result in time") from None
            got[role] = report
    finally:
        stop.set()
        for proc in (ping, echo):
            if proc is not None:
                proc.join(10.0)
                if proc.is_alive():
                    proc.terminate()
                    proc.join(5.0)
    for role in ("ping", "echo"):
        if "error" in got.get(role, {}):
            raise RuntimeError(f"{role} process failed: {got[role]['error']}")
    out = {}
    for kind in kinds:
        ping_report = dict(got["ping"][kind])
        rtts = ping_report.pop("rtts_s")
        out[kind] = {"rtt_ms": summarize_ms(rtts), **ping_report, "echo": got["echo"][kind], "endpoint": endpoint}
    return out


def _site_cmd(site: str, *flags: str) -> list[str]:
    return [sys.executable, "-m", "telecath.cli", site, *flags]


def _wait_ready(proc: subprocess.Popen, what: str, timeout: float = 30.0) -> None:
    """Read the child's stdout until its JSON 'ready' event (reader thread: no blocking read forever)."""
    found = threading.Event()

    def reader() -> None:
        for line in proc.stdout:
            try:
                if json.loads(line).get("event") == "ready":
                    found.set()
            except (ValueError, AttributeError):
                pass

    threading.Thread(target=reader, daemon=True).start()
    end = time.monotonic() + timeout
    while not found.wait(0.1):
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode} before it was ready")
        if time.monotonic() > end:
            raise RuntimeError(f"{what} not ready within {timeout:g} s")


def run_control(args) -> dict:
    """(c): real master and follower site processes, both at 1 kHz, scripted handle steps."""
    from transport.ports import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = f"latbench{os.getpid()}c"
    master_duration = args.seconds + CONTROL_SKIP_S + 0.5
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="telecath-latency-") as tmp:
        f_sum, m_sum = Path(tmp, "follower.json"), Path(tmp, "master.json")
        follower = subprocess.Popen(
            _site_cmd("follower", "--record-apply", "--listen", endpoint, "--session", session, "--rate", "1000",
                      "--summary", str(f_sum), "--events"),
            stdout=subprocess.PIPE, text=True, env=env)
        master = None
        try:
            _wait_ready(follower, "telecath follower")
            master = subprocess.Popen(
                _site_cmd("master", "--operator", "steps", "--record-steps", "--connect", endpoint, "--session",
                          session, "--rate", "1000", "--duration", f"{master_duration:g}", "--summary", str(m_sum),
                          "--events"),
                stdout=subprocess.PIPE, text=True, env=env)
            _wait_ready(master, "telecath master")
            log(f"(c control) master and follower running on {endpoint} for {master_duration:g} s")
            t0 = time.monotonic()
            while master.poll() is None:
                time.sleep(0.5)
                elapsed = time.monotonic() - t0
                if elapsed > master_duration + 30:
                    raise RuntimeError("telecath master did not stop after its --duration")
                if int(elapsed) != int(elapsed - 0.5):
                    log(f"(c control) {elapsed:4.1f}/{master_duration:g} s")
            if master.returncode != 0:
                raise RuntimeError(f"telecath master exited with {master.returncode}")
        finally:
            if master is not None and master.poll() is None:
                master.send_signal(signal.SIGTERM)
                master.wait(10)
            if follower.poll() is None:
                follower.send_signal(signal.SIGTERM)
            try:
                follower.wait(15)
            except subprocess.TimeoutExpired:
                follower.kill()
                follower.wait()
        if follower.returncode != 0:
            raise RuntimeError(f"telecath follower exited with {follower.returncode}")
        fs = json.loads(f_sum.read_text())
        ms = json.loads(m_sum.read_text())
    return analyze_control(ms, fs) | {"endpoint": endpoint}


def _first_at_or_after(events: list[tuple[int, float]]):
    """For events (seq, t): a function seq -> time of the first event (in time order) with seq' >= seq."""
    events = sorted(events, key=lambda e: e[1])
    running_max, times = [], []
    best = -1
    for seq, t in events:
        if seq > best:  # only new maxima can be the first to reach a seq
            best = seq
            running_max.append(seq)
            times.append(t)

    def lookup(seq: int) -> float | None:
        i = bisect_left(running_max, seq)
        return times[i] if i < len(times) else None

    return lookup


def analyze_control(master_summary: dict, follower_summary: dict) -> dict:
    steps = master_summary.get("step_events", [])
    engages = [e for e in master_summary.get("engage_events", []) if e.get("event") == "engage"]
    if not engages:
        raise RuntimeError("the master never engaged (no feedback from the follower?)")
    t_from = engages[0]["t"] + CONTROL_SKIP_S
    apply_at = _first_at_or_after([tuple(x) for x in follower_summary.get("apply_times", [])])
    seen_at = _first_at_or_after([tuple(x) for x in master_summary.get("feedback_seen_at", [])])
    apply_lat, fb_lat, phase = [], [], []
    unmatched_apply = unmatched_fb = 0
    used = [s for s in steps if s["t_sent"] >= t_from]
    t_end = master_summary.get("t") or max((s["t_sent"] for s in steps), default=math.inf)
    holds = [h for h in follower_summary.get("hold_events", []) if h["t"] < t_end]  # not the one at exit
    for step in used:
        ta = apply_at(step["seq"])
        tf = seen_at(step["seq"])
        if ta is None:
            unmatched_apply += 1
        else:
            apply_lat.append(ta - step["t_sent"])
            phase.append((ta - step["t_sent"]) % PERIOD_S)
        if tf is None:
            unmatched_fb += 1
        else:
            fb_lat.append(tf - step["t_sent"])
    return {
        "apply_latency_ms": summarize_ms(apply_lat),
        "feedback_latency_ms": summarize_ms(fb_lat),
        # Follower tick start minus master tick start, modulo the period. Both loops keep absolute
        # deadlines, so this is fixed for a run but random between runs: apply latency is the
        # one-way transit rounded up to the follower's next tick, i.e. in (one-way, one-way + 1 period].
        "loop_phase_ms": summarize_ms(phase),
        "steps_total": len(steps),
        "steps_used": len(used),
        "unmatched_apply": unmatched_apply,
        "unmatched_feedback": unmatched_fb,
        "engage_events": master_summary.get("engage_events", []),
        "follower_hold_events": follower_summary.get("hold_events", []),
        "follower_holds_while_measuring": holds,
        "master_loop": master_summary.get("loop"),
        "follower_loop": follower_summary.get("loop"),
        "follower_dropped": follower_summary.get("dropped"),
        "master_rtt_heartbeat_ms": master_summary.get("rtt_ms"),
    }


def measure_inprocess_costs(n: int = 20000) -> dict:
    """CPU cost (µs) of the stack's per-message work, single thread, no Zenoh, no contention."""
    from follower_site.safety import CommandGate, SafetyConfig
    from telecath.core.joints import Forces, Joints
    from telecath.core.messages import Feedback, MasterCommand, Mode, decoder_for, encode
    from transport.impairment import ImpairedInlet, ImpairmentSpec
    from transport.stats import StreamStats

    clock = time.monotonic
    zero, no_force = Joints.ZERO, Forces.ZERO
    sid = secrets.token_hex(8)
    cmd_dec, fb_dec = decoder_for("command"), decoder_for("feedback")

    def per_call_us(fn) -> float:
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for i in range(1, n + 1):
                fn(i)
            best = min(best, (time.perf_counter() - t0) / n)
        return round(best * 1e6, 3)

    def build_cmd(i):
        return MasterCommand(session_id=sid, seq=i, t_send=clock(), setpoint=zero, velocity=zero, engaged=True,
                             engage_epoch=1)

    cmd_bytes = encode(build_cmd(1))
    stats = StreamStats()
    costs = {
        "build_and_encode_command": per_call_us(lambda i: encode(build_cmd(i))),
        "decode_command": per_call_us(lambda i: cmd_dec.decode(cmd_bytes)),
        "stream_stats_observe": per_call_us(lambda i: stats.observe(i, 0.0, 0.001)),
    }
    seq = [0]

    def validate(i):
        seq[0] += 1
        c = MasterCommand(session_id=sid, seq=seq[0], t_send=clock(), setpoint=zero, velocity=zero, engaged=True,
                          engage_epoch=1)
        safety.check(c, clock(), zero, Mode.ENGAGED, lambda _sid: True)

    safety = CommandGate(SafetyConfig())
    cmd_build = per_call_us(lambda i: build_cmd(i))
    costs["validate_on_command"] = round(per_call_us(validate) - cmd_build, 3)  # minus building the command
    costs["validation_rejected"] = sum(safety.drops.values())

    def build_fb(i):
        return encode(Feedback(session_id=sid, seq=i, t_send=clock(), force=no_force, measured=zero, command_seq=i))

    fb_bytes = build_fb(1)
    costs["build_and_encode_feedback"] = per_call_us(build_fb)
    costs["decode_feedback"] = per_call_us(lambda i: fb_dec.decode(fb_bytes))

    # The whole zero-impairment receive path minus Zenoh: ImpairedInlet -> decode -> stats -> handler.
    sink = deque(maxlen=MAILBOX_SIZE)
    stats2 = StreamStats()

    def deliver(payload):
        now = clock()
        m = cmd_dec.decode(payload)
        stats2.observe(m.seq, m.t_send, now)
        sink.append((m, now))

    inlet = ImpairedInlet(ImpairmentSpec(), 1, deliver, None)
    costs["receive_path_command"] = per_call_us(lambda i: inlet.push(cmd_bytes))
    costs["stack_work_per_round_trip"] = round(
        costs["build_and_encode_command"] + costs["receive_path_command"] + costs["validate_on_command"]
        + costs["build_and_encode_feedback"] + costs["decode_feedback"] + costs["stream_stats_observe"], 3)
    return costs


# =============================================================================== output

def print_table(result: dict) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # plain fallback
        for key in ("bare_rtt_ms", "stack_rtt_ms", "apply_latency_ms", "feedback_latency_ms"):
            print(key, result.get(key))
        print("ratio", result.get("ratio_stack_over_bare"), "targets", result.get("targets"))
        return
    console = Console(file=sys.stdout, highlight=False, width=120)
    t = Table(title=f"telecath latency (loopback, 1 kHz, {result['seconds']:g} s each)")
    for col in ("measurement", "n", "median ms", "p90 ms", "p99 ms", "max ms", "lost"):
        t.add_column(col, justify="right" if col != "measurement" else "left")

    def row(label, s, lost=""):
        if not s:
            return
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        t.add_row(label, str(s["n"]), fmt(s["median"]), fmt(s["p90"]), fmt(s["p99"]), fmt(s["max"]), str(lost))

    d = result.get("details", {})
    row("(a) bare Zenoh RTT", result.get("bare_rtt_ms"), d.get("bare", {}).get("lost", ""))
    row("(b) stack message-path RTT", result.get("stack_rtt_ms"), d.get("stack", {}).get("lost", ""))
    row("(c) step -> follower applies", result.get("apply_latency_ms"), d.get("control", {}).get("unmatched_apply", ""))
    row("(c) step -> master sees feedback", result.get("feedback_latency_ms"),
        d.get("control", {}).get("unmatched_feedback", ""))
    console.print(t)
    if result.get("ratio_stack_over_bare") is not None:
        console.print(f"ratio (b)/(a) of medians: {result['ratio_stack_over_bare']:.3f}"
                      + (f"   (of p99s: {result['ratio_p99_stack_over_bare']:.3f})"
                         if result.get("ratio_p99_stack_over_bare") else ""))
    stack = d.get("stack")
    if stack:
        echo = stack.get("echo", {})
        console.print(f"(b) validation: {echo.get('accepted')} accepted, {echo.get('rejected')} rejected "
                      f"{echo.get('rejected_by_reason') or ''}; hand-off mailbox never drained (no control tick in (b)), "
                      f"so it overwrote its oldest {echo.get('mailbox_full')} times")
    for key in ("bare", "stack"):
        if key in d and d[key]["echo"].get("one_way_ms"):
            e = d[key]["echo"]
            fwd, cb = e["one_way_ms"]["median"], e["echo_callback_ms"]["median"]
            back = d[key]["rtt_ms"]["median"] - fwd - cb
            console.print(f"({'a' if key == 'bare' else 'b'}) RTT split (medians): pinger->echo handler {fwd:.3f} ms, "
                          f"echo callback {cb:.3f} ms (p99 {e['echo_callback_ms']['p99']:.3f}), "
                          f"rest (back to the pinger's handler) ~{back:.3f} ms")
    for key in ("bare", "stack"):
        if key in d:
            sl = d[key]["send_lateness_ms"]
            console.print(f"({'a' if key == 'bare' else 'b'}) pinger send lateness vs 1 ms deadline: median "
                          f"{sl['median']} ms, p99 {sl['p99']} ms; skipped ticks {d[key]['skipped_ticks']}")
    ctl = d.get("control")
    if ctl:
        for site in ("master", "follower"):
            loop = ctl.get(f"{site}_loop") or {}
            console.print(f"(c) {site} loop: {loop.get('loop_hz')} Hz, overruns {loop.get('overruns')}, "
                          f"period jitter p99 {loop.get('period_jitter_p99_us')} µs, max "
                          f"{loop.get('period_jitter_max_us')} µs")
        ph = ctl["loop_phase_ms"]
        console.print(f"(c) follower tick phase after the master's (mod 1 ms): median {ph['median']} ms "
                      f"(p90 {ph['p90']} ms); apply latency = one-way transit rounded up to the "
                      "next follower tick, so it moves by up to 1 ms between runs")
        console.print(f"(c) steps used {ctl['steps_used']} of {ctl['steps_total']} (first "
                      f"{CONTROL_SKIP_S:g} s after engage skipped); follower HOLDs while measuring: "
                      f"{len(ctl['follower_holds_while_measuring'])} (the one at master exit not counted)")
    costs = d.get("inprocess_us")
    if costs:
        console.print("in-process CPU cost per message (µs, one thread, no Zenoh): "
                      + ", ".join(f"{k} {v}" for k, v in costs.items()))
    tg = result.get("targets", {})
    for key, label in (("stack_median_below_1ms", "(b) median < 1 ms"),
                       ("ratio_at_most_1_3", "(b)/(a) <= 1.3"),
                       ("control_within_stack_plus_two_periods",
                        f"(c) medians <= (b) median + 2 periods = {result.get('control_target_ms')} ms")):
        if key in tg:
            console.print(f"target {label}: {'MET' if tg[key] else 'MISSED'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="measured duration of each part (default 10)")
    parser.add_argument("--quick", action="store_true", help="2 s per part (smoke run; not for the targets)")
    parser.add_argument("--only", default="abc", help="parts to run, e.g. 'ab' (default abc)")
    parser.add_argument("--switch-interval", type=float, default=None, metavar="S",
                        help="sys.setswitchinterval in the (a)/(b) child processes (investigation; default: "
                             "Python's 0.005)")
    parser.add_argument("--block", type=float, default=1.0, metavar="S",
                        help="(a) and (b) alternate in blocks of about this long (default 1 s)")
    parser.add_argument("--no-inprocess", action="store_true", help="skip the in-process cost measurement")
    args = parser.parse_args(argv)
    if args.quick:
        args.seconds = 2.0
    if args.seconds <= 0:
        parser.error("--seconds must be > 0")
    only = set(args.only)
    if not only <= set("abc"):
        parser.error("--only: letters a, b, c")

    result: dict = {"seconds": args.seconds, "period_ms": PERIOD_S * 1e3}
    details: dict = {}
    started = time.monotonic()
    kinds = [kind for letter, kind in (("a", "bare"), ("b", "stack")) if letter in only]
    if kinds:
        log(f"({'/'.join(k for k in 'ab' if k in only)}) ping-pong {' and '.join(kinds)}, interleaved ...")
        details.update(run_pingpong(kinds, args))
    if "bare" in details:
        result["bare_rtt_ms"] = details["bare"]["rtt_ms"]
    if "stack" in details:
        result["stack_rtt_ms"] = details["stack"]["rtt_ms"]
        result["stack_rejected"] = details["stack"]["echo"].get("rejected")
    if "c" in only:
        log("(c) control latency, master + follower sites ...")
        details["control"] = run_control(args)
        result["apply_latency_ms"] = details["control"]["apply_latency_ms"]
        result["feedback_latency_ms"] = details["control"]["feedback_latency_ms"]
    if not args.no_inprocess:
        details["inprocess_us"] = measure_inprocess_costs()

    targets = {}
    bare, stack = result.get("bare_rtt_ms"), result.get("stack_rtt_ms")
    if stack and stack["median"] is not None:
        targets["stack_median_below_1ms"] = stack["median"] < 1.0
    if bare and stack and bare["median"] and stack["median"] is not None:
        result["ratio_stack_over_bare"] = round(stack["median"] / bare["median"], 4)
        result["ratio_p99_stack_over_bare"] = round(stack["p99"] / bare["p99"], 4) if bare["p99"] else None
        targets["ratio_at_most_1_3"] = result["ratio_stack_over_bare"] <= 1.3
    if stack and stack["median"] is not None and "control" in details:
        limit = stack["median"] + 2 * PERIOD_S * 1e3
        result["control_target_ms"] = round(limit, 4)
        a, f = result["apply_latency_ms"], result["feedback_latency_ms"]
        targets["control_within_stack_plus_two_periods"] = (
            a["median"] is not None and f["median"] is not None and a["median"] <= limit and f["median"] <= limit)
        result["control_p99s_within_target"] = (  # informational: p99 of ~50 steps is nearly their max
            a["p99"] is not None and f["p99"] is not None and a["p99"] <= limit and f["p99"] <= limit)
    result["targets"] = targets
    result["wall_s"] = round(time.monotonic() - started, 1)
    result["details"] = details
    print_table(result)
    sys.stdout.flush()
    print(json.dumps(result, default=str), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
