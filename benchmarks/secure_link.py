#!/usr/bin/env python3
"""What the secure deployment costs (issue 12): the demo's round trip and loop jitter over TLS
(mutual TLS + access control, through a router) versus plain TCP, and the time to open a session.
Not a test: it measures, side by side in one run.

Links (``--links``, comma-separated, run interleaved round by round so they share the machine's load):

    tcp-direct   follower listens on tcp/127.0.0.1, master connects (peer to peer: ``telecath demo``)
    tcp-router   both sites clients of a plain router on tcp/127.0.0.1 (run in this process)
    tls-router   the same through a ``telecath deploy init`` router: mutual TLS + ACL (``demo --secure``)
    tls-noacl    mutual TLS, the router's access control removed (what the ACL itself costs)
    quic-router  the deployment over QUIC (endpoints and link protocols switched to quic; mTLS + ACL)

Each run starts the two real site processes (the same supervisor as ``telecath demo``), lets the
master run ``--duration`` seconds and reads both sites' summaries: the master's heartbeat RTT
(p50/p95/max), each loop's period jitter (p99/max) and the follower's command jitter (RFC 3550).

Session opening: ``--opens N`` clients open and close a session against each router in turn
(``zenoh.open`` alone, and ``open_session`` with the TLS preflight of the config's files).

Prints tables, then as the LAST stdout line one JSON object. Progress goes to stderr.

    python benchmarks/secure_link.py                       # 5 links x 3 rounds x 5 s + opens: ~2.5 min
    python benchmarks/secure_link.py --rounds 1 --duration 3 --links tcp-router,tls-router --opens 10
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import zenoh  # noqa: E402

from telecath.core.status import FollowerSummary, MasterSummary, load_summary  # noqa: E402
from telecath.experiments.supervisor import SitePair  # noqa: E402
from transport.deployment.layout import DeploymentPlan, RouterEndpoint, init_deployment  # noqa: E402
from transport.ports import free_tcp_port  # noqa: E402
from transport.session import TransportConfig, open_session, transport_from_file  # noqa: E402

LINKS = ("tcp-direct", "tcp-router", "tls-router", "tls-noacl", "quic-router")


def _strip_comments(text: str) -> dict:
    return json.loads("\n".join(line for line in text.splitlines() if not line.startswith("//")))


class LinkSetup:
    """One link kind: its router (None for peer to peer), each site's flags, a client config to time opens."""

    def __init__(self, kind: str, work: Path):
        self.kind = kind
        self.router = None
        port = free_tcp_port()
        if kind == "tcp-direct":
            endpoint = f"tcp/127.0.0.1:{port}"
            self.links = {"follower": ["--listen", endpoint], "master": ["--connect", endpoint]}
            self.client = TransportConfig(mode="peer", connect=(endpoint,))
            return
        if kind == "tcp-router":
            endpoint = f"tcp/127.0.0.1:{port}"
            self.router = open_session(TransportConfig(mode="router", listen=(endpoint,)))
            flags = ["--mode", "client", "--connect", endpoint]
            self.links = {"master": flags, "follower": flags}
            self.client = TransportConfig(mode="client", connect=(endpoint,))
            return
        directory = Path(tempfile.mkdtemp(prefix=f"{kind}-deployment-", dir=work))
        init_deployment(directory, DeploymentPlan(("bench",), (RouterEndpoint.parse(f"tls/127.0.0.1:{port}"),),
                                                  bind="127.0.0.1"))
        if kind in ("tls-noacl", "quic-router"):
            for path in directory.glob("*.json5"):
                config = _strip_comments(path.read_text())
                if kind == "tls-noacl":
                    config.pop("access_control", None)
                else:
                    for section in ("listen", "connect"):
                        config[section]["endpoints"] = [e.replace("tls/", "quic/")
                                                        for e in config[section]["endpoints"]]
                    config["transport"]["link"]["protocols"] = ["quic"]
                path.write_text(json.dumps(config))
        self.router = open_session(transport_from_file(str(directory / "router.json5")))
        self.links = {site: ["--config", str(directory / f"{site}.json5")] for site in ("master", "follower")}
        self.client = transport_from_file(str(directory / "observer.json5"))

    def close(self) -> None:
        if self.router is not None:
            self.router.close()


def run_demo(setup: LinkSetup, duration: float, work: Path) -> dict:
    log_dir = Path(tempfile.mkdtemp(prefix=f"{setup.kind}-", dir=work))
    with SitePair(log_dir, ["--session", "bench"], "unused", links=setup.links) as sites:
        sites.start_follower("--summary", str(log_dir / "follower.json"))
        sites.start_master("--duration", str(duration), "--summary", str(log_dir / "master.json"))
        sites.wait_master(duration, setup.kind)
    master = load_summary(log_dir / "master.json", MasterSummary)
    follower = load_summary(log_dir / "follower.json", FollowerSummary)
    command = follower.link.get("master/command")
    return {
        "rtt_p50_ms": master.rtt_ms.p50, "rtt_p95_ms": master.rtt_ms.p95, "rtt_max_ms": master.rtt_ms.max,
        "master_jitter_p99_us": master.loop.period_jitter_p99_us, "master_jitter_max_us": master.loop.period_jitter_max_us,
        "follower_jitter_p99_us": follower.loop.period_jitter_p99_us,
        "follower_jitter_max_us": follower.loop.period_jitter_max_us,
        "command_jitter_ms": command.jitter_ms if command else None, "accepted": follower.accepted,
        "engaged": any(e.event == "engage" for e in master.engage_events),
    }


def time_opens(setups: list[LinkSetup], n: int) -> dict[str, dict]:
    """Median / p95 / max milliseconds to open (and separately close) a client session, interleaved."""
    raw: dict[str, list[float]] = {s.kind: [] for s in setups}
    full: dict[str, list[float]] = {s.kind: [] for s in setups}
    for _ in range(n):
        for setup in setups:
            if setup.kind == "tcp-direct":
                continue
            conf = setup.client.to_zenoh()
            t0 = time.perf_counter()
            zenoh.open(conf).close()
            raw[setup.kind].append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            open_session(setup.client).close()
            full[setup.kind].append((time.perf_counter() - t0) * 1e3)
    return {kind: {"zenoh_open_close_ms": _stats(raw[kind]), "open_session_close_ms": _stats(full[kind])}
            for kind in raw if raw[kind]}


def _stats(values: list[float]) -> dict:
    ordered = sorted(values)
    return {"median": round(statistics.median(ordered), 2), "p95": round(ordered[int(0.95 * (len(ordered) - 1))], 2),
            "max": round(ordered[-1], 2), "n": len(ordered)}


def _median(rows: list[dict], key: str):
    values = [r[key] for r in rows if r.get(key) is not None]
    return round(statistics.median(values), 3) if values else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--links", default=",".join(LINKS))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=5.0, help="master run per link and round (s)")
    parser.add_argument("--opens", type=int, default=20, help="session opens per router (0: none)")
    args = parser.parse_args()
    kinds = [k.strip() for k in args.links.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in LINKS]
    if unknown:
        parser.error(f"--links: unknown {unknown}; expected some of {','.join(LINKS)}")
    work = Path(tempfile.mkdtemp(prefix="secure-link-"))
    runs: dict[str, list[dict]] = {k: [] for k in kinds}
    errors: dict[str, str] = {}
    for round_no in range(args.rounds):
        for kind in kinds:
            if kind in errors:
                continue
            print(f"round {round_no + 1}/{args.rounds}: {kind}", file=sys.stderr, flush=True)
            setup = None
            try:
                setup = LinkSetup(kind, work)
                runs[kind].append(run_demo(setup, args.duration, work))
            except Exception as exc:  # a link kind this wheel cannot do is a result, not a crash
                errors[kind] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            finally:
                if setup is not None:
                    setup.close()
    opens = {}
    if args.opens > 0:
        setups = []
        try:
            for kind in kinds:
                if kind not in errors and kind != "tcp-direct":
                    setups.append(LinkSetup(kind, work))
            print(f"timing {args.opens} session opens per router", file=sys.stderr, flush=True)
            opens = time_opens(setups, args.opens)
        finally:
            for setup in setups:
                setup.close()
    keys = ("rtt_p50_ms", "rtt_p95_ms", "rtt_max_ms", "master_jitter_p99_us", "master_jitter_max_us",
            "follower_jitter_p99_us", "follower_jitter_max_us", "command_jitter_ms")
    table = {k: {key: _median(rows, key) for key in keys} | {"runs": len(rows), "all_engaged": all(r["engaged"] for r in rows)}
             for k, rows in runs.items() if rows}
    print(f"{'link':<12} {'runs':>4} {'RTT p50':>8} {'p95':>7} {'max':>7}  {'m jit p99':>9} {'max':>7}  "
          f"{'f jit p99':>9} {'max':>7}  {'cmd jit':>7}   (medians over runs; ms, µs, µs, ms)")
    for kind, row in table.items():
        print(f"{kind:<12} {row['runs']:>4} {row['rtt_p50_ms']:>8} {row['rtt_p95_ms']:>7} {row['rtt_max_ms']:>7}  "
              f"{row['master_jitter_p99_us']:>9} {row['master_jitter_max_us']:>7}  {row['follower_jitter_p99_us']:>9} "
              f"{row['follower_jitter_max_us']:>7}  {row['command_jitter_ms']:>7}")
    for kind, error in errors.items():
        print(f"{kind:<12} failed: {error}")
    if opens:
        print(f"\n{'router':<12} {'zenoh.open+close ms (median/p95/max)':>38} {'open_session (with preflight)':>32}")
        for kind, row in opens.items():
            z, s = row["zenoh_open_close_ms"], row["open_session_close_ms"]
            print(f"{kind:<12} {z['median']:>22} / {z['p95']} / {z['max']} {s['median']:>20} / {s['p95']} / {s['max']}")
    print(json.dumps({"machine": {"python": platform.python_version(), "cpus": __import__("os").cpu_count(),
                                  "zenoh": _zenoh_version()},
                      "duration_s": args.duration, "rounds": args.rounds, "links": table, "raw": runs,
                      "errors": errors, "opens": opens}))
    return 0


def _zenoh_version() -> str:
    from importlib.metadata import version

    return version("eclipse-zenoh")


if __name__ == "__main__":
    sys.exit(main())
