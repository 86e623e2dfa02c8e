"""Emulated boards on pseudo-terminals for the serial tests: the board loop runs on a thread."""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

from transport.serial.pty_board import BoardRuntime, LineFaults, PtyLine


@contextlib.contextmanager
def emulated(model, tmp_path: Path, faults: LineFaults = LineFaults(), name: str = "board"):
    """Yield (runtime, link path, events) while ``model`` runs behind a pty linked at tmp_path/name;
    each event's fields carry ``at``, when the board's thread reported it (time.monotonic)."""
    link = str(tmp_path / name)
    events: list[tuple[str, dict]] = []
    ready = threading.Event()

    def on_event(event, **fields):
        events.append((event, {**fields, "at": time.monotonic()}))
        if event in ("ready", "replugged"):
            ready.set()

    runtime = BoardRuntime(model, PtyLine(link), faults, on_event=on_event)
    stop = threading.Event()
    thread = threading.Thread(target=runtime.run, args=(stop,), daemon=True)
    thread.start()
    assert ready.wait(10.0), "the emulated board did not start"
    try:
        yield runtime, link, events
    finally:
        stop.set()
        thread.join(timeout=10.0)


def event_time(events: list[tuple[str, dict]], name: str) -> float | None:
    """When the board reported the first event ``name`` (None: not yet)."""
    return next((fields["at"] for event, fields in events if event == name), None)


def wait_until(condition, timeout_s: float, step=None) -> bool:
    """Poll ``condition`` (calling ``step()`` first each turn) until true or the deadline; the result."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if step is not None:
            step()
        if condition():
            return True
        time.sleep(0.001)
    return bool(condition())
