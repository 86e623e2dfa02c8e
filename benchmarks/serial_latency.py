#!/usr/bin/env python3
"""Serial latency through the board emulator's pseudo-terminal (issue 14, item 6). Not a test: it measures.

The host side is the shipped link (transport/serial/port.py: pyserial, reader thread, decoder);
the board side is ``telecath board-emulator --board follower`` in its own process (McuSim
behind the protocol, 1 kHz board tick). Every host tick (1 kHz) sends a FollowerSetpoint; the
latency of setpoint seq S is from just before its write to the arrival (reader thread's clock)
of the first FollowerState whose applied_seq is S: host write, pty, board read and apply, the
wait for the board's next tick, its state write, pty, host decode. Printed beside the computed
wire time of the two frames at 1 and 2 Mbaud (a pty has no baud rate: the wire time is what a
real UART adds) and the bandwidth budget (docs/serial.md).

    python benchmarks/serial_latency.py [--seconds 10] [--budget] [--demo N [--rate-limit] [--rt-priority N [--rt-io-priority M]]]

``--demo N``: N pairs of ``telecath demo --headless --json`` runs (the same scripted operator,
``--seconds`` and settings: ``--rate-limit``, ``--rt-priority N`` go to both), in-process simulation
and ``--boards emulated`` alternated so the machine's load drifts over both alike; prints each run's
tracking error RMS per DOF, its dropped commands, feeder faults and HOLDs, and for the emulated runs
the board emulators' own tick gaps (a real board is never descheduled; an emulator process on a
loaded machine is), then the ratio emulated / in-process per DOF: each pair's, their median and
range, and that of the means (the target: within 10 %), and the load average. The demo has no
randomness without impairment flags: a pair differs only in ``--boards``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from transport.serial.budget import markdown_table, wire_time_s  # noqa: E402
from transport.serial.messages import BoardKind, FollowerSetpoint, FollowerState  # noqa: E402
from transport.serial.port import PortSpec, SerialLink  # noqa: E402


def start_emulator(port: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "telecath.cli", "board-emulator", "--board", "follower",
                             "--port", port], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    line = proc.stdout.readline()
    if json.loads(line).get("event") != "ready":
        raise SystemExit(f"emulator did not start: {line!r}")
    return proc


def measure(link: SerialLink, seconds: float) -> tuple[np.ndarray, int]:
    arrivals: list[tuple[int, float]] = []  # (applied_seq, arrival) of every state
    ingest = link.ingest

    def recording_ingest(data: bytes, t: float) -> None:  # every state's arrival, not only the newest
        before = link.latest()
        ingest(data, t)
        latest = link.latest()
        if latest is not None and latest is not before:
            arrivals.append((latest[0].applied_seq, latest[1]))

    link.ingest = recording_ingest
    sent: list[tuple[int, float]] = []
    zeros = (0.0,) * 5
    t_next = time.monotonic()
    end = t_next + seconds
    while t_next < end:
        time.sleep(max(0.0, t_next - time.monotonic() - 2e-4))  # then spin: the GIL is free meanwhile
        while time.monotonic() < t_next:
            pass
        t = time.monotonic()
        seq = link.send(FollowerSetpoint(zeros, zeros, zeros, grippers=0, planned_at_us=0))
        if seq is not None:
            sent.append((seq, t))
        t_next += 1e-3
    time.sleep(0.05)
    # a setpoint superseded before the board's next tick is answered by the first state that applied a later one
    applied = np.maximum.accumulate(np.array([a for a, _ in arrivals]))
    t_arr = np.array([t for _, t in arrivals])
    seqs, t_sent = np.array([s for s, _ in sent]), np.array([t for _, t in sent])
    idx = np.searchsorted(applied, seqs, side="left")
    ok = idx < applied.size
    return (t_arr[idx[ok]] - t_sent[ok]) * 1e3, int((~ok).sum())


def _board_timing(log_dir: Path) -> dict:
    """Each board emulator's tick gaps from its ``stopped`` line (telecath board-emulator)."""
    timing = {}
    for board in ("follower", "master"):
        path = log_dir / f"{board}-board.stderr"
        lines = [line for line in path.read_text().splitlines() if "stopped {" in line] if path.exists() else []
        if lines:
            stopped = json.loads(lines[-1].split("stopped ", 1)[1])
            timing[board] = {"max_tick_gap_ms": stopped["max_tick_gap_ms"],
                             "ticks_later_than_ms": stopped["ticks_later_than_ms"]}
    return timing


def _demo(boards: str, seconds: float, settings: list[str]) -> dict:
    log_dir = Path(tempfile.mkdtemp(prefix=f"telecath-demo-{boards}-"))
    out = subprocess.run([sys.executable, "-m", "telecath.cli", "demo", "--headless", "--json", "--duration",
                          f"{seconds:g}", "--boards", boards, "--keep-logs", str(log_dir), *settings],
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    if out.returncode != 0:
        raise SystemExit(f"telecath demo --boards {boards} failed: {out.stderr.strip()[-2000:]}")
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    feeder = summary.get("feeder") or {}
    result = {"tracking_error_rms": summary["tracking_error_rms"], "dropped": summary["dropped"],
              "feeder_faults": sorted({f["fault"] for f in feeder.get("faults", [])}),
              "feeder_fault_count": feeder.get("fault_count", 0),
              "holds": [h["reason"] for h in summary["hold_events"]], "load_avg_1min": round(os.getloadavg()[0], 2)}
    if boards == "emulated":
        result["board_timing"] = _board_timing(log_dir)
    shutil.rmtree(log_dir, ignore_errors=True)
    return result


DOFS = ("T_mm", "R_deg", "B_deg")


def pair_ratios(sim: list[dict], emulated: list[dict]) -> dict:
    """Tracking error RMS emulated / in-process per DOF: each pair's (run i of each kind, run side by
    side), their median and range, and the ratio of the means."""
    pairs = [{k: round(e["tracking_error_rms"][k] / s["tracking_error_rms"][k], 3) for k in DOFS}
             for s, e in zip(sim, emulated)]
    mean = {name: {k: float(np.mean([r["tracking_error_rms"][k] for r in runs])) for k in DOFS}
            for name, runs in (("sim", sim), ("emulated", emulated))}
    return {"per_pair": pairs,
            "median": {k: round(float(np.median([p[k] for p in pairs])), 3) for k in DOFS},
            "range": {k: [min(p[k] for p in pairs), max(p[k] for p in pairs)] for k in DOFS},
            "of_means": {k: round(mean["emulated"][k] / mean["sim"][k], 3) for k in DOFS},
            "mean_tracking_error_rms": {n: {k: round(v, 4) for k, v in m.items()} for n, m in mean.items()}}


def compare_demo(pairs: int, seconds: float, settings: list[str]) -> int:
    """``pairs`` × (in-process, emulated) with the same operator, duration and ``settings`` (demo flags)."""
    runs: dict[str, list[dict]] = {"sim": [], "emulated": []}
    for _ in range(pairs):
        for boards in ("sim", "emulated"):
            runs[boards].append(_demo(boards, seconds, settings))
            print(boards, json.dumps(runs[boards][-1]), flush=True)
    loads = [r["load_avg_1min"] for rs in runs.values() for r in rs]
    print(json.dumps({"seconds": seconds, "pairs": pairs, "settings": settings,
                      "ratio_emulated_over_sim": pair_ratios(runs["sim"], runs["emulated"]),
                      "dropped_total": {b: sum(sum(r["dropped"].values()) for r in rs) for b, rs in runs.items()},
                      "feeder_faults_total": {b: sum(r["feeder_fault_count"] for r in rs) for b, rs in runs.items()},
                      "load_avg_1min": [min(loads), max(loads)], "cpus": os.cpu_count()}, indent=2))
    return 0


# ----------------------------------------------------------------------------------------- the line model
class _LineBoard:
    """McuSim behind a modelled serial line, in simulated time (no processes, no clocks): the board
    ticks ``phi_s`` after each host tick, a state takes ``up_s`` to the host, a setpoint ``down_s`` to
    the board, which applies it at arrival. A FollowerMcu for the shipped MechanismFollowerDevice.
    ``stamped``: a setpoint carries the board time of the state it was planned on, and the board
    starts it that far along its feed-forward, as the shipped driver and boards do (False: a
    version-1 board, which applied it as if planned at arrival)."""

    def __init__(self, mcu, phi_s: float, up_s: float, down_s: float, stamped: bool = True):
        self.mcu, self.phi, self.up, self.down, self.now = mcu, phi_s, up_s, down_s, 0.0
        self.stamped = stamped
        self.pending: list = []  # (arrival, method, args)
        self.states: list = []  # (delivery, reading, applied_seq)
        self._reading = mcu.read()

    def home(self, timeout_s: float = 120.0) -> bool:
        ok = self.mcu.home(timeout_s)
        self.t0 = np.ceil(self.mcu.t * 1e3) / 1e3 + 1.0  # the host's first tick
        self.mcu.step_to(self.t0)
        self.mcu.t = self.t0 + self.phi - self.mcu.dt  # the board's tick phase against the host's
        self._next_tick, self._reading = self.mcu.t + self.mcu.dt, self.mcu.read()
        return ok

    def step_to(self, _now: float) -> None:
        while True:
            arrival = self.pending[0][0] if self.pending else np.inf
            if min(arrival, self._next_tick) > self.now:
                break
            if arrival <= self._next_tick:
                _, method, args = self.pending.pop(0)
                if method == "set_targets":
                    *args, planned_at = args
                    args.append(self.mcu.t - planned_at if self.stamped else 0.0)
                getattr(self.mcu, method)(*args)
            else:
                self.mcu.step_to(self._next_tick + 1e-12)
                self.states.append((self._next_tick + self.up, self.mcu.read()))
                self._next_tick += self.mcu.dt
        while self.states and self.states[0][0] <= self.now + 1e-12:
            _, self._reading = self.states.pop(0)

    def read(self):
        return self._reading

    def set_targets(self, position, velocity, accel) -> None:
        self.pending.append((self.now + self.down, "set_targets", (position, velocity, accel, self._reading.t)))

    def set_grippers(self, cart_closed: bool, forward_closed: bool) -> None:
        self.pending.append((self.now + self.down, "set_grippers", (cart_closed, forward_closed)))

    def hold(self) -> None:
        self.pending.append((self.now + self.down, "hold", ()))


def line_model(seconds: float, line: tuple[float, float, float] | None, handle: str = "ideal",
               stamped: bool = True) -> list[float]:
    """Tracking error RMS (T mm, R deg, B deg) of the shipped mechanism device following the demo's
    sweep, as the follower core counts it (the command minus the measured joints, every tick), in
    simulated time: in process (``line`` None) or over a line (phi, up, down in s). ``handle``: the
    master reads the sweep ideally (an ideal sensor), as raw encoder counts, or through the encoder
    line (master_site/encoder.py EncoderFit, as the serial driver does). ``stamped``: see _LineBoard."""
    from follower_site.mcu_sim import McuSim
    from follower_site.mechanism_device import MechanismConfig, MechanismFollowerDevice
    from master_site.encoder import EncoderFit
    from master_site.serial_device import EXPECTED_COUNT_SIZE
    from sim.scripted import motion_by_name
    from telecath.core.joints import Joints

    config = MechanismConfig()
    mcu = McuSim(config.mcu_config())
    board = _LineBoard(mcu, *line, stamped=stamped) if line is not None else None
    device = MechanismFollowerDevice(config, board or mcu)
    device.home(120.0)
    t0 = board.t0 if board is not None else mcu.t
    start, sweep, fit = device.measured_js(), motion_by_name("sweep"), EncoderFit()
    errors = []
    for k in range(int(seconds * 1000)):
        now = t0 + k * 1e-3
        if board is not None:
            board.now = now
        device.update(now)
        q = sweep(k * 1e-3)[0].as_tuple()
        if handle != "ideal":
            counts = [round(v / c) for v, c in zip(q, EXPECTED_COUNT_SIZE)]
            q = [n * c for n, c in zip(counts, EXPECTED_COUNT_SIZE)]
            if handle == "fit":
                fit.update(k * 1e-3, q)
                q = fit.position(k * 1e-3)
        setpoint = Joints.of(q) + start
        errors.append((setpoint - device.measured_js()).as_tuple())
        device.servo_jp(setpoint)
        device.write(now)
    return [round(float(v), 4) for v in np.sqrt(np.mean(np.square(errors), axis=0))]


LINE_CASES = (  # (label, line (phi, up, down) s, handle, stamped)
    ("in process, ideal handle", None, "ideal", True),
    ("line, 0 ticks late (phi 0.5 ms, up/down 0.2 ms)", (5e-4, 2e-4, 2e-4), "ideal", True),
    ("line, 1 tick late (phi 0.1 ms, up/down 0.2 ms)", (1e-4, 2e-4, 2e-4), "ideal", True),
    ("line, 2 ticks late (phi 0.5 ms, up/down 0.6 ms)", (5e-4, 6e-4, 6e-4), "ideal", True),
    ("line, 1 tick late, setpoints unstamped (a version-1 board)", (1e-4, 2e-4, 2e-4), "ideal", False),
    ("line, 2 ticks late, setpoints unstamped (a version-1 board)", (5e-4, 6e-4, 6e-4), "ideal", False),
    ("in process, handle as raw encoder counts", None, "counts", True),
    ("in process, handle through the encoder estimator", None, "fit", True),
    ("line, 0 ticks late, handle through the encoder estimator", (5e-4, 2e-4, 2e-4), "fit", True),
    ("line, 1 tick late, handle through the encoder estimator", (1e-4, 2e-4, 2e-4), "fit", True),
    ("line, 2 ticks late, handle through the encoder estimator", (5e-4, 6e-4, 6e-4), "fit", True),
)


def compare_line_model(seconds: float) -> int:
    """Each case's tracking error, its ratio to the ideal in-process case and to the in-process case that
    reads the same handle (the fair comparison: the serial driver reads the emulated board's counts through
    the encoder estimator, while ``telecath demo`` in process reads the scripted handle ideally)."""
    base = {}
    for label, line, handle, stamped in LINE_CASES:
        rms = line_model(seconds, line, handle, stamped)
        if line is None:
            base.setdefault(handle, rms)
        same = base.get(handle, rms)
        print(json.dumps({"case": label, "tracking_error_rms": dict(zip(DOFS, rms)),
                          "ratio": {k: round(v / b, 3) for k, v, b in zip(DOFS, rms, base["ideal"])},
                          "ratio_same_handle": {k: round(v / b, 3) for k, v, b in zip(DOFS, rms, same)}}), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--budget", action="store_true", help="print the bandwidth budget table only")
    ap.add_argument("--demo", type=int, metavar="N", help="compare N demo runs on emulated boards with N in-process")
    ap.add_argument("--line-model", action="store_true", help="the offline model of the line and the handle's "
                    "encoder (simulated time: the shipped mechanism, McuSim and encoder estimator)")
    ap.add_argument("--rate-limit", action="store_true", help="--demo: both kinds run telecath demo --rate-limit")
    ap.add_argument("--rt-priority", metavar="N", help="--demo: both kinds run telecath demo --rt-priority N (the "
                    "sites' loops and, emulated, the board emulators SCHED_FIFO)")
    ap.add_argument("--rt-io-priority", metavar="M", help="--demo: and --rt-io-priority M (the sites' other threads)")
    args = ap.parse_args()
    if args.budget:
        print(markdown_table())
        return 0
    if args.line_model:
        return compare_line_model(args.seconds)
    if args.demo:
        settings = [*(["--rate-limit"] if args.rate_limit else []),
                    *(["--rt-priority", args.rt_priority] if args.rt_priority else []),
                    *(["--rt-io-priority", args.rt_io_priority] if args.rt_io_priority else [])]
        return compare_demo(args.demo, args.seconds, settings)
    sys.setswitchinterval(0.0005)  # as the sites do: the reader thread gets the GIL promptly
    port = str(Path(tempfile.mkdtemp(prefix="telecath-bench-")) / "follower.tty")
    proc = start_emulator(port)
    try:
        link = SerialLink.open(PortSpec(port, text=f"serial:{port}"), BoardKind.FOLLOWER, "bench", FollowerState)
        try:
            lat, unanswered = measure(link, args.seconds)
            status = link.status(time.monotonic())
        finally:
            link.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    wire = {baud: (wire_time_s(FollowerSetpoint, baud) + wire_time_s(FollowerState, baud)) * 1e3
            for baud in (1_000_000, 2_000_000)}
    result = {
        "setpoints": int(lat.size + unanswered), "answered": int(lat.size),
        "setpoint_to_state_ms": {"median": round(float(np.median(lat)), 3), "p99": round(float(np.percentile(lat, 99)), 3),
                                 "max": round(float(lat.max()), 3)},
        "wire_time_ms (setpoint + state frames)": {f"{b // 1000} kBd": round(w, 3) for b, w in wire.items()},
        "board_tick_ms": 1.0, "crc_errors": status.crc_errors, "lost_frames": status.lost_frames,
    }
    print(json.dumps(result, indent=2))
    print(markdown_table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
