"""Read-only observation of a session: status queries, never a publication on control keys."""

from __future__ import annotations

import json
import threading

from telecath.core import keys
from transport.session import TransportConfig, open_session


class Observer:
    """Queries ``telecath/<session>/*/status`` and keeps the latest snapshot per site."""

    def __init__(self, session: str, connect: str | None = None, transport: TransportConfig | None = None,
                 query_timeout_s: float = 0.5):
        self.session = session
        transport = transport or TransportConfig(mode="peer", connect=(connect,) if connect else ())
        self._zenoh = open_session(transport)
        self._timeout = query_timeout_s
        self.latest: dict[str, dict] = {}
        self._pace = threading.Event()

    def poll(self) -> dict[str, dict]:
        selector = f"{keys.ROOT}/{self.session}/*/status"
        for reply in self._zenoh.get(selector, timeout=self._timeout):
            if reply.ok is None:
                continue
            try:
                status = json.loads(reply.ok.payload.to_bytes())
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            site = status.get("site")
            if site in keys.SITES:
                self.latest[site] = status
        return self.latest

    def wait_next(self, period_s: float) -> None:
        """Pace the polling loop (nothing to synchronize with: queries are stateless)."""
        self._pace.wait(period_s)

    def close(self) -> None:
        self._zenoh.close()


def render_overview(session: str, latest: dict, elapsed: float, duration: float, impairment: dict):
    """A rich renderable of both sites' latest status (pure function of the snapshot)."""
    from rich.table import Table

    table = Table(title=f"telecath demo — session {session} — {elapsed:4.1f}/{duration:g} s", expand=False)
    table.add_column("")
    table.add_column("master")
    table.add_column("follower")
    m, f = latest.get("master", {}), latest.get("follower", {})

    def joints(d):
        if not d:
            return "-"
        return f"T {d['T_mm']:7.2f} mm  R {d['R_deg']:7.1f}°  B {d['B_deg']:6.1f}°"

    table.add_row("mode", str(m.get("mode", "no data")), str(f.get("mode", "no data")))
    table.add_row("joints", joints(m.get("setpoint")), joints(f.get("measured")))
    mloop, floop = m.get("loop") or {}, f.get("loop") or {}
    table.add_row("loop", f"{mloop.get('loop_hz', '-')} Hz p99 {mloop.get('period_jitter_p99_us', '-')} µs",
                  f"{floop.get('loop_hz', '-')} Hz p99 {floop.get('period_jitter_p99_us', '-')} µs")
    mr, fr = m.get("rtt_ms") or {}, f.get("rtt_ms") or {}
    table.add_row("RTT p50/p95", f"{mr.get('p50', '-')} / {mr.get('p95', '-')} ms",
                  f"{fr.get('p50', '-')} / {fr.get('p95', '-')} ms")
    fl = (f.get("link") or {}).get("master/command") or {}
    ml = (m.get("link") or {}).get("follower/feedback") or {}
    table.add_row("rx loss", f"{ml.get('loss', '-')} (feedback)", f"{fl.get('loss', '-')} (command)")
    table.add_row("dropped", "", json.dumps(f.get("dropped") or {}))
    table.add_row("impairment", impairment.get("follower_to_master", ""), impairment.get("master_to_follower", ""))
    return table
