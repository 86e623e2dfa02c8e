"""The Foxglove layout that opens a session's view (live or recorded) all at once, built with
``foxglove.layouts`` and shipped as ``deploy/foxglove/telecath.json``.

Left: the 3D scene in the follower's world frame (centerline, tip paths, mechanism, tip poses,
frames). Right, in tabs: joints (commanded versus measured, per DOF), forces (sensed by the
follower, felt as the master reports), link (RTT, loss, loop jitter), modes (both sites' modes
over time and the transition log). Regenerate after changing a topic or field::

    python -m telecath.observe.foxglove_layout          # writes deploy/foxglove/telecath.json
    python -m telecath.observe.foxglove_layout --check  # exit 1 if the shipped file differs
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from foxglove import layouts as fl

from telecath.observe.foxglove_scene import (
    BASE_FRAME,
    TOPIC_CATHETER,
    TOPIC_EVENTS,
    TOPIC_MECHANISM,
    TOPIC_PATHS,
    TOPIC_TIP_DESIRED,
    TOPIC_TIP_MEASURED,
    WORLD_FRAME,
    link_topic,
    mirror_topic,
)

LAYOUT_FILE = Path(__file__).resolve().parents[2] / "deploy" / "foxglove" / "telecath.json"
STATE = mirror_topic("follower", "state")
FEEDBACK = mirror_topic("follower", "feedback")
MASTER_STATUS = mirror_topic("master", "status")
FOLLOWER_LINK, MASTER_LINK = link_topic("follower"), link_topic("master")
DOFS = (("T", 0, "mm"), ("R", 1, "deg"), ("B", 2, "deg"))


def _series(path: str, label: str, style: str = "solid") -> fl.PlotSeries:
    return fl.PlotSeries(value=path, label=label, enabled=True, line_style=style, timestamp_method="receiveTime")


def _plot(title: str, series: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True, y_axis_label=y_label,
                                                           time_window_mode="sliding", following_view_width=20.0))


def _column(*panels) -> fl.SplitContainer:
    return fl.SplitContainer(direction="column", items=[fl.SplitItem(content=p) for p in panels])


def scene_panel() -> fl.ThreeDeePanel:
    shown = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    arrow = {TOPIC_TIP_MEASURED: "#f08c1a", TOPIC_TIP_DESIRED: "#33cc4d"}
    topics = {topic: shown for topic in (TOPIC_CATHETER, TOPIC_PATHS, TOPIC_MECHANISM)}
    topics |= {topic: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color=colour,
                                                       arrow_scale=(0.01, 0.0015, 0.0015))
               for topic, colour in arrow.items()}
    camera = fl.ThreeDeeCameraState(distance=0.45, perspective=True, phi=55.0, theta_offset=35.0,
                                    target=(0.0, 0.0, 0.0))
    return fl.ThreeDeePanel(title="catheter (follower world frame, m)", config=fl.ThreeDeeConfig(
        fixed_frame=WORLD_FRAME, follow_tf=BASE_FRAME, follow_mode="follow-position", topics=topics,
        camera_state=camera, scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(
            show_label=True, axis_size=0.02))))


def joints_tab() -> fl.SplitContainer:
    return _column(*(_plot(f"{name} ({unit})", [_series(f"{STATE}.commanded[{i}]", "commanded", "dashed"),
                                                _series(f"{STATE}.measured[{i}]", "measured")], unit)
                     for name, i, unit in DOFS))


def forces_tab() -> fl.SplitContainer:
    return _column(
        _plot("translation force (N)", [_series(f"{FEEDBACK}.force[0]", "sensed (follower)"),
                                        _series(f"{MASTER_STATUS}.force.T_n", "felt (master status)", "dashed")],
              "N"),
        _plot("rotation and bending torque (mN·m)", [
            _series(f"{FEEDBACK}.force[1]", "R sensed"), _series(f"{FEEDBACK}.force[2]", "B sensed"),
            _series(f"{MASTER_STATUS}.force.R_mnm", "R felt", "dashed"),
            _series(f"{MASTER_STATUS}.force.B_mnm", "B felt", "dashed")], "mN·m"))


def link_tab() -> fl.SplitContainer:
    return _column(
        _plot("RTT (ms)", [_series(f"{MASTER_LINK}.rtt_p50_ms", "master p50"),
                           _series(f"{MASTER_LINK}.rtt_p95_ms", "master p95", "dashed"),
                           _series(f"{FOLLOWER_LINK}.rtt_p50_ms", "follower p50")], "ms"),
        _plot("loss (fraction)", [_series(f"{FOLLOWER_LINK}.loss.master_command", "master → follower commands"),
                                  _series(f"{MASTER_LINK}.loss.follower_feedback", "follower → master feedback")],
              "fraction"),
        _plot("loop period jitter p99 (µs)", [_series(f"{FOLLOWER_LINK}.loop_jitter_p99_us", "follower"),
                                              _series(f"{MASTER_LINK}.loop_jitter_p99_us", "master")], "µs"))


def modes_tab() -> fl.SplitContainer:
    transitions = fl.StateTransitionsPanel(title="modes", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=f"{STATE}.mode", label="follower", timestamp_method="receiveTime"),
               fl.StateTransitionsSeries(value=f"{MASTER_STATUS}.mode", label="master",
                                         timestamp_method="receiveTime")],
        show_points=True))
    log = fl.LogPanel(title="mode transitions", config=fl.LogConfig(topic_to_render=TOPIC_EVENTS, show_name=True,
                                                                     show_level=True))
    return _column(transitions, log)


def layout() -> fl.Layout:
    tabs = fl.TabContainer(tabs=[fl.TabItem(title="joints", content=joints_tab()),
                                 fl.TabItem(title="forces", content=forces_tab()),
                                 fl.TabItem(title="link", content=link_tab()),
                                 fl.TabItem(title="modes", content=modes_tab())])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=scene_panel()), fl.SplitItem(proportion=2, content=tabs)]))


def layout_json() -> str:
    """The layout as the shipped file holds it (indented, sorted keys, final newline)."""
    return json.dumps(json.loads(layout().to_json()), indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the shipped layout is stale")
    args = parser.parse_args(argv)
    text = layout_json()
    if args.check:
        current = LAYOUT_FILE.read_text(encoding="utf-8") if LAYOUT_FILE.is_file() else ""
        if current != text:
            print(f"{LAYOUT_FILE}: stale; run python -m telecath.observe.foxglove_layout", file=sys.stderr)
            return 1
        return 0
    LAYOUT_FILE.parent.mkdir(parents=True, exist_ok=True)
    LAYOUT_FILE.write_text(text, encoding="utf-8")
    print(f"wrote {LAYOUT_FILE}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
