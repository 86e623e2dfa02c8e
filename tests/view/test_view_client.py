"""``telecath view`` against a real client: a Foxglove WebSocket protocol client (advertise -> subscribe ->
message data) decodes the scene of a running demo by the advertised schemas, and a recording made beside
it decodes channel by channel without project code."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from sim.catheter.rod import DEFAULT_STATIC_INTERVALS
from tests.conftest import REPO
from tests.observe._mcap_decode import decode_every_message
from tests.view._foxglove_client import foxglove_client, wait_for_port
from transport.ports import free_tcp_port

SESSION = "viewtest"
NODES = DEFAULT_STATIC_INTERVALS + 1  # the follower's shape source: the rod statics' nodes
SCENE_TOPICS = ["/scene/catheter", "/tf", "/follower/state/json", "/scene/mechanism"]


def _cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "telecath.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env=dict(os.environ, PYTHONUNBUFFERED="1"))


@pytest.fixture
def demo_with_view(tmp_path):
    """``telecath demo --view`` (sweep operator, 25 s) and its ports; stopped whatever happens."""
    site_port, view_port = free_tcp_port(), free_tcp_port()
    demo = _cli("demo", "--headless", "--session", SESSION, "--duration", "25", "--port", str(site_port),
                "--view", "--view-port", str(view_port), "--keep-logs", str(tmp_path / "logs"))
    try:
        yield site_port, view_port, demo
    finally:
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            try:
                demo.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                demo.kill()
                demo.communicate()


@pytest.mark.integration
def test_a_foxglove_client_sees_the_centerline_move_with_the_models_nodes(demo_with_view, tmp_path):
    site_port, view_port, demo = demo_with_view
    wait_for_port(view_port, timeout_s=60)
    recording = tmp_path / "beside.mcap"
    recorder = _cli("record", "--session", SESSION, "--connect", f"tcp/127.0.0.1:{site_port}", "--out",
                    str(recording), "--duration", "6")
    with foxglove_client(view_port) as client:
        client.wait_for_channels(set(SCENE_TOPICS), timeout_s=60)
        assert client.server_info is not None and client.server_info["name"] == f"telecath {SESSION}"
        assert client.channels["/scene/catheter"]["schemaName"] == "foxglove.SceneUpdate"
        client.subscribe(SCENE_TOPICS)
        centerlines, frames, states, mechanism = [], set(), [], []
        for topic, _, message in client.messages(timeout_s=8):
            if topic == "/scene/catheter":
                entity = next(e for e in message.entities if e.id == "catheter")
                assert {kv.key: kv.value for kv in entity.metadata}["nodes"] == str(NODES)
                centerlines.append(np.array([[p.x, p.y, p.z] for p in entity.lines[0].points]))
            elif topic == "/tf":
                frames |= {t.child_frame_id for t in message.transforms}
            elif topic == "/follower/state/json":
                states.append(message)
            else:
                mechanism.append({e.id for e in message.entities})
    # 30 Hz for 8 s on a loaded machine: many shapes, each with the model's node count, and it moves
    assert len(centerlines) > 30
    assert {c.shape for c in centerlines} == {(NODES, 3)}
    moved_m = max(np.abs(c - centerlines[0]).max() for c in centerlines)
    assert moved_m > 0.002, f"the centerline moved at most {moved_m * 1e3:.2f} mm in 8 s of the sweep"
    assert {"catheter_base", "handler", "tip"} <= frames
    assert states and {"measured", "commanded", "mode"} <= set(states[-1])
    assert mechanism and mechanism[-1] == {"handler", "feeder"}
    # the recording made beside it decodes channel by channel by declared encoding and schema
    _, err = recorder.communicate(timeout=60)
    assert recorder.returncode == 0, err
    decoded, _ = decode_every_message(recording)
    shapes = decoded[f"telecath/{SESSION}/follower/shape"]
    assert shapes and all(len(s["points_cm"]) == NODES for s in shapes)
    assert len(decoded["/scene/catheter"]) == len(shapes)
    assert decoded["/follower/status/json"] and decoded["/follower/link"]
