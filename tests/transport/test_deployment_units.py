"""deploy/systemd/: the service units verify with systemd-analyze, their commands parse with
telecath's own CLI, and their restart policies cannot put a catheter back in motion by themselves."""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from telecath.cli import build_parser

UNITS = Path(__file__).resolve().parents[2] / "deploy" / "systemd"
UNIT_NAMES = ("telecath-router", "telecath-master", "telecath-follower", "telecath-recorder")
INSTALLED = "/usr/local/bin/telecath"


def read_unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str
    parser.read(UNITS / f"{name}.service")
    return parser


def telecath_argv(exec_start: str) -> list[str]:
    """The telecath arguments of an ExecStart line (also inside ``/bin/sh -c '...'``)."""
    words = shlex.split(exec_start.replace("%%", "%"))
    if words[:2] == ["/bin/sh", "-c"]:
        words = shlex.split(words[2].replace('"$STATE_DIRECTORY/', '"/var/lib/telecath/recordings/'))
        words = words[1:] if words[0] == "exec" else words
    assert words[0] == INSTALLED, exec_start
    return words[1:]


@pytest.mark.parametrize("name", UNIT_NAMES)
def test_each_unit_runs_a_command_telecath_accepts_with_the_deployment_config(name):
    service = read_unit(name)["Service"]
    argv = telecath_argv(service["ExecStart"])
    args = build_parser(argv[0]).parse_args(argv)
    assert args.zenoh_config and args.zenoh_config.startswith("/etc/telecath/")
    assert service["NoNewPrivileges"] == "yes" and service["ProtectSystem"] == "strict"
    assert service["ReadOnlyPaths"] == "/etc/telecath" and service["PrivateTmp"] == "yes"
    assert service["User"] == "telecath"


def test_restart_policies_never_bring_motion_back_by_themselves():
    # The master is where motion starts (a scripted operator engages by itself): never restarted.
    assert read_unit("telecath-master")["Service"]["Restart"] == "no"
    # A restarted follower waits for an engage made against its new id (docs/protocol.md, rule 7).
    assert read_unit("telecath-follower")["Service"]["Restart"] == "on-failure"
    for name in ("telecath-master", "telecath-follower"):
        assert "CPUSchedulingPolicy" not in read_unit(name)["Service"]  # real time for the loop thread only
        assert read_unit(name)["Service"]["LimitRTPRIO"] == "40"


def test_systemd_analyze_verifies_the_units(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed on this machine")
    for name in UNIT_NAMES:  # verify checks that ExecStart's program exists: point it at this Python
        text = (UNITS / f"{name}.service").read_text().replace(INSTALLED, sys.executable)
        (tmp_path / f"{name}.service").write_text(text)
    result = subprocess.run([tool, "verify", *(str(tmp_path / f"{n}.service") for n in UNIT_NAMES)],
                            capture_output=True, text=True, timeout=120)
    ours = [line for line in (result.stdout + result.stderr).splitlines() if str(tmp_path) in line]
    assert result.returncode == 0 and not ours, result.stdout + result.stderr
