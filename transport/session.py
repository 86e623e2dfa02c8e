"""Opening Zenoh sessions from typed transport settings (``--mode --listen --connect --config``).

Multicast scouting is off unless asked for: explicit endpoints are what works in labs,
containers and CI. Zenoh errors that are the user's to fix (port in use, unreachable
endpoint, bad config file) become one-line :class:`UserError` messages.
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from telecath.core.errors import UserError
from telecath.core.units import parse_duration
from transport.deployment import tls_files
from transport.deployment.tls_files import TlsSettings

MODES = ("peer", "client", "router")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")
DEFAULT_CONNECT_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class TransportConfig:
    """How a process joins the Zenoh network.

    connect_timeout_s: how long ``--connect`` endpoints are tried before giving up with
    an error (0: keep retrying in the background forever, as zenoh does by default).
    config_file: a Zenoh JSON5 config (TLS, auth, access control...) applied first; the
    other fields override it where given.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = False
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S
    extra: dict[str, object] = field(default_factory=dict)  # json5 path -> value

    def validate(self) -> "TransportConfig":
        if self.mode not in MODES:
            raise UserError(f"--mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        for flag, endpoints in (("--listen", self.listen), ("--connect", self.connect)):
            for ep in endpoints:
                if not _ENDPOINT.match(ep):
                    raise UserError(f"{flag}: {ep!r} is not a Zenoh endpoint (expected e.g. tcp/127.0.0.1:7447)")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise UserError("--mode client needs --connect ENDPOINT (multicast scouting is off)")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise UserError(f"--config: file not found: {self.config_file}")
        if self.connect_timeout_s < 0:
            raise UserError(f"--connect-timeout: must be >= 0, got {self.connect_timeout_s}")
        return self

    def to_zenoh(self) -> zenoh.Config:
        self.validate()
        if self.config_file:
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except zenoh.ZError as exc:
                raise UserError(f"--config: {self.config_file}: {_first_line(exc)}") from None
        else:
            conf = zenoh.Config()
        settings: dict[str, object] = {
            "mode": self.mode,
            "scouting/multicast/enabled": self.multicast_scouting,
        }
        if self.listen:
            settings["listen/endpoints"] = list(self.listen)
        if self.connect:
            settings["connect/endpoints"] = list(self.connect)
            if self.connect_timeout_s > 0:
                settings["connect/timeout_ms"] = int(self.connect_timeout_s * 1000)
                settings["connect/exit_on_failure"] = True
        settings.update(self.extra)
        for key, value in settings.items():
            try:
                conf.insert_json5(key, json.dumps(value))
            except zenoh.ZError as exc:
                raise UserError(f"zenoh config {key}: {_first_line(exc)}") from None
        return conf

    def describe(self) -> dict:
        return {
            "mode": self.mode,
            "listen": list(self.listen),
            "connect": list(self.connect),
            "config_file": self.config_file,
            "multicast_scouting": self.multicast_scouting,
        }


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    syntax = re.match(r"^\s*-->\s*(\d+):(\d+)", text)  # a JSON5 parse error: position, then "= what"
    if syntax:
        what = re.search(r"^\s*=\s*(.+)$", str(exc), re.MULTILINE)
        text = f"JSON5 syntax error at line {syntax[1]}, column {syntax[2]}" + (f": {what[1]}" if what else "")
    return re.sub(r"\s+at /\S+", "", text)  # zenoh appends Rust source locations


def open_session(config: TransportConfig) -> zenoh.Session:
    """Open a Zenoh session; user-fixable failures raise :class:`UserError`.

    The TLS files the config names are checked first (readable, chaining to its root CA, not
    expired, key matching certificate); a TLS connection that fails is diagnosed with a handshake
    of our own, so the message says whether nothing listens there or the router refused us."""
    conf = config.to_zenoh()
    tls = TlsSettings.from_json(conf.get_json("transport/link/tls"))
    tls_files.preflight(tls, f"--config {config.config_file}" if config.config_file else "zenoh config tls")
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        message = _first_line(exc)
        if "Address already in use" in message:
            raise UserError(f"--listen: address already in use ({', '.join(config.listen)})") from None
        if "Unable to connect" in message or "Timeout" in message:
            for endpoint in config.connect:
                reason = tls_files.diagnose_tls_endpoint(endpoint, tls)
                if reason is not None:
                    raise UserError(f"--connect {endpoint}: {reason}") from None
            raise UserError(
                f"--connect: cannot reach {', '.join(config.connect)} within {config.connect_timeout_s:g}s "
                "(is the peer or router running? use --connect-timeout 0 to keep retrying)"
            ) from None
        if "Cannot assign requested address" in message or "Can not create a new" in message:
            raise UserError(f"--listen: cannot listen on {', '.join(config.listen)}: {message}") from None
        raise UserError(f"cannot open Zenoh session: {message}") from None


def add_transport_arguments(parser: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    """The transport flags every site and tool shares."""
    g = parser.add_argument_group("transport (Zenoh)")
    parser.set_defaults(_default_zenoh_mode=default_mode)
    g.add_argument("--mode", default=None, choices=MODES,
                   help=f"Zenoh mode (default: the --config file's, else {default_mode})")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    g.add_argument("--config", dest="zenoh_config", metavar="FILE.json5",
                   help="Zenoh JSON5 config (TLS, auth, ACL; e.g. from telecath deploy init): its mode and "
                        "endpoints apply unless --mode, --listen or --connect are given")
    g.add_argument("--scouting", action="store_true", help="enable multicast scouting (off by default)")
    g.add_argument("--connect-timeout", default=str(DEFAULT_CONNECT_TIMEOUT_S), metavar="SECONDS",
                   help="give up on --connect after this long (0: retry forever; default 5)")


def transport_from_args(args: argparse.Namespace) -> TransportConfig:
    from_file = config_file_settings(args.zenoh_config) if args.zenoh_config else {}
    return TransportConfig(
        mode=args.mode or from_file.get("mode") or getattr(args, "_default_zenoh_mode", "peer"),
        listen=tuple(args.listen) or from_file.get("listen", ()),
        connect=tuple(args.connect) or from_file.get("connect", ()),
        config_file=args.zenoh_config,
        multicast_scouting=bool(args.scouting),
        connect_timeout_s=parse_duration(args.connect_timeout, "--connect-timeout"),
    ).validate()


def transport_from_file(path: str, **overrides) -> TransportConfig:
    """A :class:`TransportConfig` whose mode and endpoints are those of the Zenoh config file ``path``
    (e.g. a role's file from ``telecath deploy init``); ``overrides`` replace fields."""
    settings = config_file_settings(path)
    fields = {"mode": settings.get("mode") or "peer", "listen": settings.get("listen", ()),
              "connect": settings.get("connect", ()), "config_file": str(path)}
    return TransportConfig(**(fields | overrides)).validate()


def config_file_settings(path: str) -> dict:
    """The ``mode``, ``listen`` and ``connect`` endpoints a Zenoh config file sets (those it leaves at
    Zenoh's defaults are left out), so that flags can fall back on them."""
    if not Path(path).is_file():
        raise UserError(f"--config: file not found: {path}")
    try:
        conf = zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise UserError(f"--config: {path}: {_first_line(exc)}") from None
    except OSError as exc:  # unreadable (permissions)
        raise UserError(f"--config: {path}: cannot read ({exc.strerror or exc})") from None
    defaults = zenoh.Config()
    mode = json.loads(conf.get_json("mode"))
    settings: dict = {"mode": mode} if mode else {}
    for name in ("listen", "connect"):
        text = conf.get_json(f"{name}/endpoints")
        if text == defaults.get_json(f"{name}/endpoints"):
            continue
        endpoints = json.loads(text)
        if isinstance(endpoints, dict):  # per mode: {"router": [...], "peer": [...], "client": [...]}
            endpoints = endpoints.get(mode or "peer") or []
        settings[name] = tuple(endpoints)
    return settings
