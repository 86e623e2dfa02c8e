"""Site processes started by an orchestrating command (``telecath demo``, ``telecath experiment``).

A :class:`SiteChild` runs ``telecath master|follower --events ...``, reads the JSON event
lines of its stdout on a thread, waits for its ``ready`` event and stops it with SIGTERM
(then SIGKILL) so it writes its summary. :class:`SitePair` is the one supervisor of a
follower and a master that the demo and both experiments use.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from telecath.core.errors import UserError


class SiteChild:
    """A site process whose stdout carries JSON event lines."""

    def __init__(self, name: str, argv: list[str], log_dir: Path):
        self.name = name
        self.stderr_path = log_dir / f"{name}.stderr"
        self._stderr = open(self.stderr_path, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._stderr, text=True, env=env)
        self.events: list[dict] = []
        self.ready_seen = False
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            self.events.append(event)
            if event.get("event") == "ready":
                self.ready_seen = True
                self._ready.set()
        self._ready.set()  # stdout closed: the process is ending; wake any waiter

    def ready_event(self) -> dict | None:
        """The site's ``ready`` event (its transport, impairment and loop settings), once it said it."""
        return next((e for e in self.events if e.get("event") == "ready"), None)

    def wait_ready(self, timeout: float) -> None:
        """Return once the site said ``ready``; raise with its error if it ended or timed out first."""
        if not self._ready.wait(timeout):
            raise UserError(f"{self.name} site did not become ready within {timeout:g} s: {self.last_error()}")
        if not self.ready_seen or self.proc.poll() is not None:
            try:
                self.proc.wait(timeout=5.0)  # stdout closed before 'ready': let it finish writing stderr
            except subprocess.TimeoutExpired:
                pass
            raise UserError(f"{self.name} site did not start: {self.last_error()}")

    def last_error(self) -> str:
        self._stderr.flush()
        text = self.stderr_path.read_text().strip().splitlines()
        for line in reversed(text):
            if line.startswith("telecath: error:"):
                return line.removeprefix("telecath: error:").strip()
        return text[-1] if text else f"exit code {self.proc.returncode}"

    def stop(self, timeout: float = 10.0) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=2.0)
        self._stderr.close()


READY_TIMEOUT_S = 30.0  # a site's start-up: Python, numpy and scipy imports, homing the simulated feeder
SITE_COMMAND = [sys.executable, "-m", "telecath.cli"]


class SitePair:
    """A follower and a master as child processes (``telecath follower|master --events``) on one loopback
    endpoint: started in that order, each waited for until 'ready', watched while the run lasts and
    stopped (SIGTERM, then SIGKILL) when the ``with`` block ends, whatever happened.

    ``shared``: flags both sites get (session, rate, impairment); the follower listens on
    ``endpoint`` and the master connects to it, unless ``links`` gives each site's link flags
    (``telecath demo --secure``: each its ``--config`` for the router)."""

    def __init__(self, log_dir: Path, shared: list[str], endpoint: str, ready_timeout_s: float = READY_TIMEOUT_S,
                 links: dict[str, list[str]] | None = None):
        self.log_dir = log_dir
        self.shared = list(shared)
        self.endpoint = endpoint
        self.links = links or {"follower": ["--listen", endpoint], "master": ["--connect", endpoint]}
        self.ready_timeout_s = ready_timeout_s
        self.follower: SiteChild | None = None
        self.master: SiteChild | None = None

    def start_follower(self, *flags: str) -> SiteChild:
        return self._start("follower", flags)

    def start_master(self, *flags: str) -> SiteChild:
        return self._start("master", flags)

    def _start(self, site: str, flags) -> SiteChild:
        child = SiteChild(site, [*SITE_COMMAND, site, "--events", *self.shared, *self.links[site], *flags],
                          self.log_dir)
        setattr(self, site, child)  # stopped on exit even when it never became ready
        child.wait_ready(self.ready_timeout_s)
        return child

    def check_running(self, ended_on_purpose: frozenset[str] = frozenset()) -> None:
        """Raise (with its last error line) when a site ended that was meant to run; a master that
        finished with exit code 0 is fine."""
        f, m = self.follower, self.master
        if f is not None and f.proc.poll() is not None and "follower" not in ended_on_purpose:
            raise UserError(f"follower site stopped unexpectedly: {f.last_error()}")
        if m is not None and m.proc.poll() not in (None, 0) and "master" not in ended_on_purpose:
            raise UserError(f"master site failed: {m.last_error()}")

    def wait_master(self, duration_s: float, what: str, on_progress=None, grace_s: float = 20.0,
                    poll_s: float = 0.2) -> None:
        """Wait for the master to finish its ``--duration`` (``on_progress(elapsed_s)`` meanwhile)."""
        started = time.monotonic()
        deadline = started + duration_s + grace_s
        while self.master.proc.poll() is None:
            self.check_running()
            if time.monotonic() > deadline:
                raise UserError(f"{what}: the master site did not finish in time")
            if on_progress is not None:
                on_progress(min(duration_s, time.monotonic() - started))
            try:
                self.master.proc.wait(timeout=poll_s)
            except subprocess.TimeoutExpired:
                pass
        self.check_running()

    def __enter__(self) -> "SitePair":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        """Stop both (master first); again is harmless."""
        for child in (self.master, self.follower):
            if child is not None:
                child.stop()
