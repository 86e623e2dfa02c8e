"""Site processes started by an orchestrating command (``telecath demo``, ``telecath experiment``).

A :class:`SiteChild` runs ``telecath master|follower --events ...``, reads the JSON event
lines of its stdout on a thread, waits for its ``ready`` event and stops it with SIGTERM
(then SIGKILL) so it writes its summary.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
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
