#!/usr/bin/env python3
"""TCP versus TLS versus QUIC for the best-effort control streams under real kernel packet loss
(issue 12, item 8). Not a test: it measures, side by side in one run. Needs root.

Two network namespaces joined by a veth pair model the two hospitals: A runs the router and the
follower, B the master (as tests/security/test_two_hosts.py). Loss is real: an nftables rule in each
namespace's input hook drops ``--losses`` percent of the packets from the other one
(``ip saddr PEER numgen random mod 100 < L drop``), so TCP retransmits, QUIC's loss recovery runs,
and ACKs are lost too. ``--rate`` adds a token-bucket rate limit (``tc qdisc tbf``) on both veth
ends; this kernel has no netem, so the path has no added delay (its RTT is the veth's, ~0.05 ms).

Links (``--links``):

    tcp            plain TCP, the sites clients of a plain router
    tls            a ``telecath deploy init`` deployment: mutual TLS + ACL (TCP underneath)
    quic-datagram  ``deploy init --link quic``: QUIC with ``?mixed_rel=1`` on the endpoints, best-effort
                   samples as QUIC datagrams (RFC 9221), reliable traffic on a stream, one connection
    quic           the same without ``?mixed_rel=1``: one reliable QUIC stream carries everything

Every (loss, link) run starts fresh processes: router, follower, master (``--duration`` s of the
scripted operator), and one probe per namespace, a subscriber that timestamps every sample of the
command stream after it crossed B -> A and of the feedback stream after it crossed A -> B. The
clock is shared (one machine), so a sample's age ``t_recv - t_send`` is its true one-way delay.
Reported per stream: missing fraction (sequence gaps), age p50/p95/p99/max and the fraction older
than the follower's freshness limit (100 ms); from the sites: heartbeat RTT, commands accepted,
dropped as stale, HOLDs, engaged. Rounds are interleaved so every link shares the machine's load.

Prints a table, then as the LAST stdout line one JSON object. Progress goes to stderr.

    sudo python benchmarks/wan_links.py                        # 4 links x 3 losses x 2 rounds x 8 s: ~8 min
    sudo python benchmarks/wan_links.py --links tcp,quic-datagram --losses 10 --rounds 1 --duration 5
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

LINKS = ("tcp", "tls", "quic", "quic-datagram")
SESSION = "wan"
FRESHNESS_S = 0.100  # follower_site/safety.py SafetyConfig.max_age_s
WARMUP_S = 1.0  # samples in the probe's first second are connection start-up, not the steady state
CONNECT_TIMEOUT = "20"  # a handshake under 10 % loss may need retransmissions


def _run(*args: str, check: bool = True, stdin: str | None = None) -> subprocess.CompletedProcess:
    done = subprocess.run(list(args), input=stdin, capture_output=True, text=True, timeout=30)
    if check and done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {done.stderr.strip()}")
    return done


class Hospitals:
    """Namespaces A (10.203.N.1) and B (10.203.N.2) on a veth pair; loss and rate set per run."""

    def __init__(self):
        tag = os.getpid() % 100000
        self.ns = {"A": f"wan{tag}a", "B": f"wan{tag}b"}
        self.dev = {"A": f"wna{tag}", "B": f"wnb{tag}"}
        subnet = f"10.203.{tag % 250}"
        self.address = {"A": f"{subnet}.1", "B": f"{subnet}.2"}

    def __enter__(self) -> "Hospitals":
        _run("ip", "netns", "add", self.ns["A"])
        _run("ip", "netns", "add", self.ns["B"])
        _run("ip", "link", "add", self.dev["A"], "type", "veth", "peer", "name", self.dev["B"])
        for side in "AB":
            ns, dev = self.ns[side], self.dev[side]
            _run("ip", "link", "set", dev, "netns", ns)
            _run("ip", "-n", ns, "addr", "add", f"{self.address[side]}/24", "dev", dev)
            _run("ip", "-n", ns, "link", "set", dev, "up")
            _run("ip", "-n", ns, "link", "set", "lo", "up")
        return self

    def __exit__(self, *exc) -> None:
        for ns in self.ns.values():
            _run("ip", "netns", "del", ns, check=False)  # takes its end of the veth pair with it

    def set_loss(self, percent: float) -> None:
        """Drop ``percent`` % of the packets each namespace receives from the other (both directions)."""
        for side, peer in (("A", "B"), ("B", "A")):
            _run("ip", "netns", "exec", self.ns[side], "nft", "delete", "table", "inet", "wan", check=False)
            if percent > 0:
                rules = ("table inet wan {\n chain input {\n  type filter hook input priority 0; policy accept;\n"
                         f"  ip saddr {self.address[peer]} numgen random mod 100 < {int(round(percent))} drop\n }}\n}}\n")
                _run("ip", "netns", "exec", self.ns[side], "nft", "-f", "-", stdin=rules)

    def set_rate(self, rate: str) -> None:
        for side in "AB":
            _run("ip", "netns", "exec", self.ns[side], "tc", "qdisc", "replace", "dev", self.dev[side], "root",
                 "tbf", "rate", rate, "burst", "32kbit", "latency", "50ms")


class NsProcess:
    """``python ARGS`` inside a namespace; ready once ``ready_text`` appears on its output."""

    def __init__(self, ns: str, args: list[str], ready_text: str):
        self.proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, cwd=REPO,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._text = ready_text
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            if self._text in line:
                self._ready.set()
        self._ready.set()

    def wait_ready(self, timeout: float = 90.0) -> None:
        if not self._ready.wait(timeout) or self.proc.poll() is not None:
            raise RuntimeError("not ready: " + "".join(self.lines[-5:]).strip())

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._thread.join(timeout=5)


class LinkSetup:
    """One link kind in the two namespaces: each process's transport flags (router, site, probe)."""

    def __init__(self, kind: str, hospitals: Hospitals, port: int, work: Path):
        from transport.deployment.layout import DeploymentPlan, RouterEndpoint, init_deployment
        from transport.deployment.zenoh_configs import QUIC_ENDPOINT_OPTIONS

        self.kind = kind
        router_address = hospitals.address["A"]
        if kind == "tcp":
            endpoint = f"tcp/{router_address}:{port}"
            self.router = ["--listen", endpoint]
            self.probe = ["--mode", "client", "--connect", endpoint]
            self.site = {"master": self.probe, "follower": self.probe}
            return
        directory = Path(tempfile.mkdtemp(prefix=f"{kind}-", dir=work))
        link = "tls" if kind == "tls" else "quic"  # quic-datagram is what deploy init --link quic writes
        init_deployment(directory, DeploymentPlan((SESSION,), (RouterEndpoint.parse(f"tls/{router_address}:{port}"),),
                                                  link=link))
        if kind == "quic":  # the same without the datagrams: everything on one reliable QUIC stream
            for path in directory.glob("*.json5"):
                path.write_text(path.read_text().replace(QUIC_ENDPOINT_OPTIONS, ""))
        self.router = ["--config", str(directory / "router.json5")]
        self.site = {site: ["--config", str(directory / f"{site}.json5")] for site in ("master", "follower")}
        self.probe = ["--config", str(directory / "observer.json5")]


def run_once(hospitals: Hospitals, kind: str, loss: float, port: int, duration: float, work: Path) -> dict:
    setup = LinkSetup(kind, hospitals, port, work)
    log = Path(tempfile.mkdtemp(prefix=f"{kind}-{loss:g}-", dir=work))
    ns_a, ns_b = hospitals.ns["A"], hospitals.ns["B"]
    cli = ["-m", "telecath.cli"]
    started: list[NsProcess] = []
    hospitals.set_loss(loss)
    try:
        started.append(NsProcess(ns_a, [*cli, "router", *setup.router], "listening on"))
        started[-1].wait_ready()
        follower = NsProcess(ns_a, [*cli, "follower", "--events", "--session", SESSION, "--headless",
                                    "--connect-timeout", CONNECT_TIMEOUT, *setup.site["follower"],
                                    "--summary", str(log / "follower.json")], '"ready"')
        started.append(follower)
        follower.wait_ready()
        probes = {}
        for stream, ns, site in (("command", ns_a, "master"), ("feedback", ns_b, "follower")):
            probes[stream] = NsProcess(ns, [__file__, "probe", "--key", f"telecath/{SESSION}/{site}/{stream}",
                                            "--out", str(log / f"{stream}.json"), *setup.probe], "probing")
            started.append(probes[stream])
        for probe in probes.values():
            probe.wait_ready()
        master = NsProcess(ns_b, [*cli, "master", "--session", SESSION, "--duration", str(duration),
                                  "--connect-timeout", CONNECT_TIMEOUT, *setup.site["master"],
                                  "--summary", str(log / "master.json")], "\n")
        started.append(master)
        master.proc.wait(timeout=duration + 120)
        if master.proc.returncode != 0:
            raise RuntimeError(f"master exited {master.proc.returncode}: " + "".join(master.lines[-3:]).strip())
        for process in (*probes.values(), follower):
            process.stop()
    finally:
        for process in reversed(started):
            process.stop()
        hospitals.set_loss(0)
    master_summary = json.loads((log / "master.json").read_text())
    follower_summary = json.loads((log / "follower.json").read_text())
    row = {stream: stream_figures(json.loads((log / f"{stream}.json").read_text())) for stream in probes}
    dropped = follower_summary.get("dropped", {})
    rtt = master_summary.get("rtt_ms", {})
    row["sites"] = {
        "rtt_p50_ms": rtt.get("p50"), "rtt_p95_ms": rtt.get("p95"), "rtt_max_ms": rtt.get("max"),
        "accepted": follower_summary.get("accepted", 0), "dropped_stale": dropped.get("stale", 0),
        "dropped": sum(dropped.values()), "holds": follower_summary.get("holds", 0),
        "engaged": any(e["event"] == "engage" for e in master_summary.get("engage_events", [])),
        "tracking_rms": follower_summary.get("tracking_error_rms", {}),
    }
    shutil.rmtree(log, ignore_errors=True)
    return row


def stream_figures(samples: list[list[float]]) -> dict:
    """``[[seq, t_send, t_recv], ...]`` -> missing fraction and age percentiles (ms) after the warm-up."""
    if not samples:
        return {"n": 0}
    start = samples[0][2] + WARMUP_S
    steady = [s for s in samples if s[2] >= start]
    if len(steady) < 10:
        return {"n": len(steady)}
    seqs = {int(s[0]) for s in steady}
    ages = sorted((s[2] - s[1]) * 1e3 for s in steady)

    def quantile(q: float) -> float:
        return round(ages[min(len(ages) - 1, int(q * len(ages)))], 2)

    return {"n": len(steady), "missing": round(1.0 - len(seqs) / (max(seqs) - min(seqs) + 1), 4),
            "age_p50_ms": quantile(0.50), "age_p95_ms": quantile(0.95), "age_p99_ms": quantile(0.99),
            "age_max_ms": round(ages[-1], 2),
            "older_than_100ms": round(sum(a > FRESHNESS_S * 1e3 for a in ages) / len(ages), 4)}


def probe_main(argv: list[str]) -> int:
    """A read-only subscriber: every sample's (seq, t_send, t_recv) to ``--out`` when interrupted."""
    import msgspec

    from transport.session import add_transport_arguments, open_session, transport_from_args

    parser = argparse.ArgumentParser(prog="wan_links.py probe")
    parser.add_argument("--key", required=True)
    parser.add_argument("--out", required=True)
    add_transport_arguments(parser)
    args = parser.parse_args(argv)
    samples: list[tuple[int, float, float]] = []
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def on_sample(sample) -> None:
        t_recv = time.monotonic()
        message = msgspec.msgpack.decode(sample.payload.to_bytes())
        samples.append((message["seq"], message["t_send"], t_recv))

    session = open_session(transport_from_args(args))
    try:
        session.declare_subscriber(args.key, on_sample)
        print("probing", args.key, flush=True)
        stop.wait()
    finally:
        session.close()
    Path(args.out).write_text(json.dumps(list(samples)))
    return 0


def _median(rows: list[dict], *path: str):
    values = []
    for row in rows:
        for key in path:
            row = row.get(key, {}) if isinstance(row, dict) else {}
        if isinstance(row, (int, float)):
            values.append(row)
    return round(statistics.median(values), 3) if values else None


def print_table(table: dict) -> None:
    print(f"{'loss':>4} {'link':<14} {'runs':>4}  {'command age p50/p95/p99/max ms':>31} {'>100ms':>7} {'miss':>6}"
          f"  {'feedback age p50/p95/p99/max ms':>32} {'>100ms':>7}  {'RTT p50/p95/max':>17} {'stale':>5}"
          f" {'holds':>5}")
    for (loss, kind), rows in table.items():
        if not rows:
            continue

        def ages(stream: str) -> str:
            return "/".join(str(_median(rows, stream, f"age_{q}_ms")) for q in ("p50", "p95", "p99", "max"))

        rtt = "/".join(str(_median(rows, "sites", f"rtt_{q}_ms")) for q in ("p50", "p95", "max"))
        print(f"{loss:>4g} {kind:<14} {len(rows):>4}  {ages('command'):>31} "
              f"{_median(rows, 'command', 'older_than_100ms'):>7} {_median(rows, 'command', 'missing'):>6}  "
              f"{ages('feedback'):>32} {_median(rows, 'feedback', 'older_than_100ms'):>7}  {rtt:>17} "
              f"{_median(rows, 'sites', 'dropped_stale'):>5} {_median(rows, 'sites', 'holds'):>5}")


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "probe":
        return probe_main(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--links", default=",".join(LINKS))
    parser.add_argument("--losses", default="0,2,10", help="packet loss percentages, each direction")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--duration", type=float, default=8.0, help="master run per (loss, link, round) (s)")
    parser.add_argument("--rate", help="tbf rate limit on both veth ends, e.g. 20mbit (default: none)")
    args = parser.parse_args()
    kinds = [k.strip() for k in args.links.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in LINKS]
    if unknown:
        parser.error(f"--links: unknown {unknown}; expected some of {','.join(LINKS)}")
    losses = [float(v) for v in args.losses.split(",")]
    if os.geteuid() != 0 or shutil.which("nft") is None:
        parser.error("needs root and nft (apt-get install -y nftables): the loss is an nftables rule per namespace")
    work = Path(tempfile.mkdtemp(prefix="wan-links-"))
    table: dict[tuple[float, str], list[dict]] = {(loss, k): [] for loss in losses for k in kinds}
    errors: dict[str, str] = {}
    load = [os.getloadavg()[0]]
    port = 7447
    with Hospitals() as hospitals:
        if args.rate:
            hospitals.set_rate(args.rate)
        for round_no in range(args.rounds):
            for loss in losses:
                for kind in kinds:
                    port += 1
                    print(f"round {round_no + 1}/{args.rounds}: {loss:g} % {kind}", file=sys.stderr, flush=True)
                    try:
                        table[(loss, kind)].append(run_once(hospitals, kind, loss, port, args.duration, work))
                    except Exception as exc:  # a failed run is a result: say which and go on
                        errors[f"{loss:g}% {kind} round {round_no + 1}"] = f"{type(exc).__name__}: {exc}"[:300]
                    load.append(os.getloadavg()[0])
    print_table(table)
    for what, error in errors.items():
        print(f"failed: {what}: {error}")
    print(f"load average (1 min) during the run: {min(load):.1f} to {max(load):.1f} on {os.cpu_count()} CPUs")
    with contextlib.suppress(Exception):
        shutil.rmtree(work)
    print(json.dumps({"duration_s": args.duration, "rounds": args.rounds, "rate": args.rate,
                      "load_avg_1min": [round(min(load), 2), round(max(load), 2)], "cpus": os.cpu_count(),
                      "runs": {f"{loss:g}% {kind}": rows for (loss, kind), rows in table.items()},
                      "errors": errors}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
