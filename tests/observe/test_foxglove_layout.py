"""The shipped Foxglove layout is the generated one, and every topic and message path it names exists
in what the scene produces (so no panel of deploy/foxglove/telecath.json stays empty)."""

from __future__ import annotations

import json
import re
import time

from telecath.core.joints import Forces, Joints
from telecath.core.messages import CatheterShape, Feedback, FollowerState, Mode, TipState, Transition
from telecath.core.status import FollowerStatus, LoopStatus, MasterStatus, NamedForces, RttStatus, StreamStatus
from telecath.observe.foxglove_layout import LAYOUT_FILE, layout_json, main
from telecath.observe.foxglove_scene import FoxgloveScene

_SEGMENT = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def _produced() -> dict[str, object]:
    """topic -> the last message the scene made on it (JSON decoded; protobuf channels as None)."""
    scene, ns, out = FoxgloveScene(), time.time_ns(), []
    out += scene.sample("follower", "state", FollowerState(session_id="s", seq=1, t_send=0.0, mode=Mode.ENGAGED,
                                                           measured=Joints(1, 2, 3), commanded=Joints(1, 2, 3)), ns)
    out += scene.sample("follower", "feedback", Feedback(session_id="s", seq=1, t_send=0.0, force=Forces(1, 2, 3),
                                                         measured=Joints(1, 2, 3)), ns)
    out += scene.sample("follower", "event", Transition(site="follower", seq=1, t=0.0, from_mode="IDLE",
                                                        to_mode="ENGAGED", reason="engage:epoch 1"), ns)
    out += scene.sample("follower", "shape", CatheterShape(session_id="s", seq=1, t_send=0.0,
                                                           points_cm=[(16.5, 0.0, 38.0), (24.5, 0.0, 38.0)]), ns)
    out += scene.sample("follower", "tip", TipState(session_id="s", seq=1, t_send=0.0, position_cm=(24.5, 0.0, 38.0),
                                                    direction=(1.0, 0.0, 0.0)), ns)
    rtt, loop = RttStatus(p50=1.0, p95=2.0, max=3.0, n=5), LoopStatus(period_jitter_p99_us=20.0)
    out += scene.status(FollowerStatus(session="s", t=1.0, mode="ENGAGED", rtt_ms=rtt, loop=loop,
                                       link={"master/command": StreamStatus(loss=0.0)}), ns)
    out += scene.status(MasterStatus(session="s", t=1.0, mode="ENGAGED", rtt_ms=rtt, loop=loop,
                                     force=NamedForces(1, 2, 3), link={"follower/feedback": StreamStatus(loss=0.0)}),
                        ns)
    return {m.channel.topic: json.loads(m.data) if m.channel.message_encoding == "json" else None for m in out}


def _paths(node) -> list[str]:
    """Every plot/state-transition series ``value`` in the layout."""
    if isinstance(node, dict):
        found = [node["value"]] if isinstance(node.get("value"), str) and node["value"].startswith("/") else []
        return found + [p for v in node.values() for p in _paths(v)]
    if isinstance(node, list):
        return [p for v in node for p in _paths(v)]
    return []


def test_the_shipped_layout_is_the_generated_one():
    assert LAYOUT_FILE.read_text(encoding="utf-8") == layout_json()
    assert main(["--check"]) == 0


def test_every_message_path_of_the_layout_resolves_in_the_scenes_messages():
    produced = _produced()
    document = json.loads(layout_json())
    paths = _paths(document)
    assert len(paths) >= 15
    for path in paths:
        topic = max((t for t in produced if path.startswith(t + ".")), key=len, default=None)
        assert topic is not None, f"{path}: no such topic in the scene"
        value = produced[topic]
        for field, index in _SEGMENT.findall(path[len(topic):]):
            value = value[field] if field else value[int(index)]
        assert isinstance(value, (int, float, str)), (path, value)
    scene = document["content"]["items"][0]["content"]["config"]
    assert set(scene["topics"]) == {"/scene/catheter", "/scene/tip_paths", "/scene/mechanism", "/tip/measured",
                                    "/tip/desired"} <= set(produced)
    assert scene["fixedFrame"] == "world" and "/events" in produced and '"/events"' in json.dumps(document)
