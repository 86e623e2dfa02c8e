#!/usr/bin/env python3
"""What an attached live view costs the follower's loop (issue 17): loop period jitter p50/p99/max and
overruns of both sites with and without ``telecath view`` and a Foxglove client, side by side in one run.
Not a test: it measures.

Each run starts the two real site processes as ``telecath demo`` does (the same supervisor, default loop
tuning). Condition ``view``: ``telecath view`` joins the session and a Foxglove WebSocket protocol client
(``websockets``, subscribed to every advertised channel, as the Foxglove app with the shipped layout
would be) drains it; the master starts only once the client receives scene messages. Condition
``none``: the sites alone. The conditions alternate (rotated each round) on the same machine; the
table shows medians over the rounds (worst max). It also reports the view process's CPU use and, in
this process, what one shape publication costs the loop thread (``FollowerSite._publish_shape``:
centerline, encoding and ``put``; the follower does it every 33 ms in both conditions).

    python benchmarks/view_cost.py                    # 2 conditions x 3 rounds x 5 s: ~2 min
    python benchmarks/view_cost.py --rounds 1 --duration 3

Prints a table, then as the LAST stdout line one JSON object. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from telecath.experiments.supervisor import SITE_COMMAND, SiteChild, SitePair  # noqa: E402
from transport.ports import free_tcp_port  # noqa: E402

CONDITIONS = ("none", "view")
SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30's name for the Foxglove WebSocket protocol


class DrainingClient:
    """A Foxglove WebSocket client on its own thread: subscribes to every advertised channel, counts."""

    def __init__(self, port: int):
        self.port = port
        self.messages = 0
        self.bytes = 0
        self.scene_seen = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.error: BaseException | None = None

    def start(self) -> "DrainingClient":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        from websockets.sync.client import connect

        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    ws_cm = connect(f"ws://127.0.0.1:{self.port}", subprotocols=[SUBPROTOCOL], max_size=None)
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)
            with ws_cm as ws:
                subscribed: dict[int, str] = {}
                while not self._stop.is_set():
                    try:
                        frame = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        message = json.loads(frame)
                        if message.get("op") == "advertise":
                            new = [c for c in message["channels"] if c["id"] not in subscribed.values()]
                            subs = [{"id": len(subscribed) + i + 1, "channelId": c["id"]} for i, c in enumerate(new)]
                            for sub, channel in zip(subs, new):
                                subscribed[sub["id"]] = channel["topic"]
                            if subs:
                                ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        continue
                    self.messages += 1
                    self.bytes += len(frame)
                    sub_id = int.from_bytes(frame[1:5], "little")
                    if subscribed.get(sub_id) == "/scene/catheter":
                        self.scene_seen.set()
        except BaseException as exc:
            self.error = exc
            self.scene_seen.set()


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time (s) of a process so far, from /proc (None where unreadable)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def run_once(condition: str, duration: float) -> dict:
    log_dir = Path(tempfile.mkdtemp(prefix="telecath-viewcost-"))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = f"vc{os.getpid()}"
    view = client = None
    out: dict = {}
    with SitePair(log_dir, ["--session", session, "--headless"], endpoint) as sites:
        try:
            sites.start_follower("--summary", str(log_dir / "follower.json"))
            if condition == "view":
                port = free_tcp_port()
                view = SiteChild("view", [*SITE_COMMAND, "view", "--session", session, "--connect", endpoint,
                                          "--port", str(port)], log_dir)
                client = DrainingClient(port).start()
                if not client.scene_seen.wait(60) or client.error is not None:
                    raise RuntimeError(f"the view client saw no scene: {client.error or view.last_error()}")
            cpu_before, t_before = (cpu_seconds(view.proc.pid), time.monotonic()) if view else (None, None)
            sites.start_master("--duration", f"{duration:g}", "--summary", str(log_dir / "master.json"))
            sites.wait_master(duration, f"view_cost {condition}")
            if view is not None:
                cpu_after = cpu_seconds(view.proc.pid)
                if cpu_before is not None and cpu_after is not None:
                    out["view_cpu_percent"] = round(100 * (cpu_after - cpu_before) / (time.monotonic() - t_before), 1)
                out["client_messages_per_s"] = round(client.messages / max(1e-9, time.monotonic() - t_before))
        finally:
            if client is not None:
                client.stop()
            if view is not None:
                view.stop()
    for site in ("master", "follower"):
        loop = json.loads((log_dir / f"{site}.json").read_text())["loop"]
        out[site] = {k: loop[k] for k in ("period_jitter_p50_us", "period_jitter_p99_us", "period_jitter_max_us",
                                          "overruns", "ticks")}
    return out


def shape_publish_cost(n: int = 3000) -> dict:
    """Loop-thread cost of one shape publication (µs), as FollowerSite._publish_shape makes it."""
    from follower_site.catheter_sim import CatheterSim
    from follower_site.shape import ShapePublisher, TipMapShape
    from sim.tip_map_data import load_default_tip_map
    from telecath.core.joints import Joints
    from transport.link import SiteLink
    from transport.session import TransportConfig, open_session

    z = open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{free_tcp_port()}",)))
    link = SiteLink(z, f"vcs{os.getpid()}", "follower")
    try:
        sim = CatheterSim(load_default_tip_map()[0])
        sim.step(Joints(10.0, 30.0, 20.0))
        publisher = ShapePublisher(link, TipMapShape(sim))
        times = []
        for _ in range(n):
            start = time.perf_counter()
            publisher.put("0123456789abcdef", 1.0, sim.joints, 1)
            times.append(time.perf_counter() - start)
    finally:
        link.close()
        z.close()
    times.sort()
    return {"p50_us": round(times[n // 2] * 1e6, 1), "p99_us": round(times[int(n * 0.99)] * 1e6, 1),
            "max_us": round(times[-1] * 1e6, 1), "per_s_at_30_hz_us": round(30 * times[n // 2] * 1e6)}


def aggregate(runs: list[dict]) -> dict:
    return {"p50_us": statistics.median(r["period_jitter_p50_us"] for r in runs),
            "p99_us": statistics.median(r["period_jitter_p99_us"] for r in runs),
            "p99_us_runs": [r["period_jitter_p99_us"] for r in runs],
            "max_us": max(r["period_jitter_max_us"] for r in runs),
            "overruns": sum(r["overruns"] for r in runs), "rounds": len(runs)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0, help="master --duration per run, s (default 5)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of both conditions (default 3)")
    args = parser.parse_args()
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    machine = {"cpus": cpus, "platform": platform.platform(), "python": platform.python_version(),
               "loadavg_at_start": [round(v, 2) for v in os.getloadavg()]}
    runs: dict[str, list[dict]] = {c: [] for c in CONDITIONS}
    for k in range(args.rounds):
        for condition in CONDITIONS[k % 2:] + CONDITIONS[:k % 2]:
            print(f"round {k + 1}/{args.rounds} {condition} ...", file=sys.stderr, flush=True)
            runs[condition].append(run_once(condition, args.duration))
    shape = shape_publish_cost()
    table = {c: {site: aggregate([r[site] for r in runs[c]]) for site in ("master", "follower")} for c in CONDITIONS}
    view_cpu = [r["view_cpu_percent"] for r in runs["view"] if "view_cpu_percent" in r]
    client_rate = [r["client_messages_per_s"] for r in runs["view"] if "client_messages_per_s" in r]
    print(f"loop period jitter at 1 kHz with and without an attached view, {cpus} CPUs, {args.duration:g} s runs, "
          f"{args.rounds} round(s); load average at start {machine['loadavg_at_start']}")
    header = f"{'condition':10} | {'follower p50':>12} {'p99':>6} {'max':>8} {'ovr':>4} | " \
             f"{'master p50':>10} {'p99':>6} {'max':>8} {'ovr':>4} | follower p99 per round"
    print(header)
    print("-" * len(header))
    for c in CONDITIONS:
        f, m = table[c]["follower"], table[c]["master"]
        print(f"{c:10} | {f['p50_us']:12.1f} {f['p99_us']:6.1f} {f['max_us']:8.1f} {f['overruns']:4d} | "
              f"{m['p50_us']:10.1f} {m['p99_us']:6.1f} {m['max_us']:8.1f} {m['overruns']:4d} | {f['p99_us_runs']}")
    print(f"view process CPU: {view_cpu} % (of one core) while a client took {client_rate} messages/s")
    print(f"one shape publication on the loop thread: p50 {shape['p50_us']} µs, p99 {shape['p99_us']} µs "
          f"(30 per s: {shape['per_s_at_30_hz_us']} µs/s)")
    print(json.dumps({"machine": machine, "duration_s": args.duration, "rounds": args.rounds, "table": table,
                      "view_cpu_percent": view_cpu, "client_messages_per_s": client_rate,
                      "shape_publish": shape, "runs": runs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
