"""A session as Foxglove channels: JSON mirrors of the typed streams and a 3D scene in Foxglove's
well-known schemas.

:class:`FoxgloveScene` is pure: decoded telecath messages (and status snapshots) in, a list of
:class:`FoxgloveMessage` (channel, encoded bytes, log time) out. The live view
(:mod:`telecath.observe.view`) logs them to a ``foxglove-sdk`` WebSocket server; recordings
(:mod:`telecath.observe.foxglove_mcap`) write them as MCAP channels beside the exact received
bytes. Topics are session-independent, so one layout (``deploy/foxglove/telecath.json``) opens
both.

Channels (docs/recording.md, "Foxglove channels"):

* ``/<site>/<stream>/json`` (``/follower/state/json``, ``/master/command/json``...): the message as
  JSON, schema ``telecath.<Struct>`` (JSON Schema from ``msgspec.json.schema``); ``/<site>/status/json``:
  the status snapshot; ``/<site>/link``: :class:`LinkMetrics` (RTT, loss, loop jitter) flattened for plots.
* ``/scene/catheter`` (``foxglove.SceneUpdate``): the centerline as a line, a tissue wall when the
  follower simulates one; ``/scene/tip_paths``: the desired tip path (ideal kinematics of the
  commanded joints, as the path experiments score it) and the measured one (the ``tip`` stream);
  ``/scene/mechanism``: the handler, the feeder with its two grippers and the shaft between them,
  schematic boxes (sizes below) coloured by gripper state.
* ``/tf`` (``foxglove.FrameTransforms``): ``world`` (the follower's world frame, docs/catheter.md)
  to ``catheter_base`` (the active section's base, z along the insertion axis), ``handler`` and
  ``tip`` (x along the tip direction); ``/tip/measured`` and ``/tip/desired``
  (``foxglove.PoseInFrame``); ``/events`` (``foxglove.Log``): mode transitions of both sites.

Lengths in the scene are metres (Foxglove's convention); the world frame is the follower's,
converted from cm. Protobuf encoding and schemas come from ``foxglove-sdk`` (``foxglove.messages``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import msgspec
import numpy as np
from foxglove import messages as fg
from scipy.spatial.transform import Rotation

from telecath.core.messages import CatheterShape, FollowerState, TipState, Transition
from telecath.core.status import FollowerStatus, MasterStatus

WORLD_FRAME = "world"
BASE_FRAME = "catheter_base"
HANDLER_FRAME = "handler"
TIP_FRAME = "tip"

TOPIC_CATHETER = "/scene/catheter"
TOPIC_PATHS = "/scene/tip_paths"
TOPIC_MECHANISM = "/scene/mechanism"
TOPIC_TF = "/tf"
TOPIC_TIP_MEASURED = "/tip/measured"
TOPIC_TIP_DESIRED = "/tip/desired"
TOPIC_EVENTS = "/events"

CM = 0.01  # m per cm
CATHETER_DIAMETER_M = 0.0023  # 7 Fr, drawn thickness of the centerline
# Schematic mechanism (cm): the feeder ends at the active section's base at T = 0; the handler rides
# behind it and moves with T. Sizes only for the drawing; docs/follower.md has the real mechanism.
FEEDER_LENGTH_CM = 13.78  # the rack
FEEDER_SIZE_CM = (3.0, 3.0)  # across the axis
HANDLER_GAP_CM = 4.0  # between the handler's front face and the feeder's rear at T = 0
HANDLER_SIZE_CM = (8.0, 5.0, 5.0)  # along, across, across
GRIPPER_SIZE_CM = (1.0, 2.0, 2.0)
WALL_SIZE_CM = (8.0, 8.0, 0.2)  # across, across, thickness (a plane across the insertion axis)
PATH_SECONDS = 10.0  # the tip paths show the last 10 s
PATH_RATE_HZ = 50.0  # points per second kept in each path
PATHS_MAX_HZ = 5.0  # how often the paths are re-sent (each carries all its points)
TIP_MAX_HZ = 50.0  # tip pose and frame (the tip stream runs at 250 Hz)

_GRIP_COLOURS = {"CLOSED": (0.2, 0.8, 0.3), "CLOSING": (0.95, 0.75, 0.2), "OPENING": (0.95, 0.75, 0.2),
                 "OPEN": (0.6, 0.6, 0.6)}
_LOG_LEVEL = {"HOLD": fg.LogLevel.Warning, "FAULT": fg.LogLevel.Error, "FOLLOWER_LOST": fg.LogLevel.Warning,
              "FOLLOWER_HOLD": fg.LogLevel.Warning}


@dataclass(frozen=True)
class ChannelSpec:
    """A Foxglove channel: topic, message encoding and schema (name, encoding, bytes)."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass(frozen=True)
class FoxgloveMessage:
    channel: ChannelSpec
    data: bytes
    log_time_ns: int


class LinkMetrics(msgspec.Struct, kw_only=True):
    """One site's link and loop figures from its status snapshot, flattened for plots (``/<site>/link``).

    ``loss``: per received stream (``<peer>_<stream>``, e.g. ``master_command``), the fraction lost;
    RTT from the site's heartbeats (ms); the loop's period jitter p99 (µs) and overruns."""

    site: str
    t: float
    rtt_p50_ms: float | None = None
    rtt_p95_ms: float | None = None
    rtt_max_ms: float | None = None
    loss: dict[str, float] = {}
    loop_jitter_p99_us: float | None = None
    overruns: int = 0


def json_schema(struct_type) -> bytes:
    """JSON Schema of a msgspec type with the type itself at the root (``$defs`` kept beside it)."""
    schema = msgspec.json.schema(struct_type)
    ref = schema.get("$ref", "")
    defs = schema.get("$defs", {})
    name = ref.rsplit("/", 1)[-1]
    root = {**defs[name], "$defs": defs} if name in defs else schema
    return msgspec.json.encode(root)


def json_channel(topic: str, struct_type) -> ChannelSpec:
    return ChannelSpec(topic, "json", f"telecath.{struct_type.__name__}", "jsonschema", json_schema(struct_type))


def _proto_channel(topic: str, message_type) -> ChannelSpec:
    schema = message_type.get_schema()
    return ChannelSpec(topic, "protobuf", schema.name, schema.encoding, bytes(schema.data))


_SCENE = fg.SceneUpdate
CATHETER_CHANNEL = _proto_channel(TOPIC_CATHETER, _SCENE)
PATHS_CHANNEL = _proto_channel(TOPIC_PATHS, _SCENE)
MECHANISM_CHANNEL = _proto_channel(TOPIC_MECHANISM, _SCENE)
TF_CHANNEL = _proto_channel(TOPIC_TF, fg.FrameTransforms)
TIP_MEASURED_CHANNEL = _proto_channel(TOPIC_TIP_MEASURED, fg.PoseInFrame)
TIP_DESIRED_CHANNEL = _proto_channel(TOPIC_TIP_DESIRED, fg.PoseInFrame)
EVENTS_CHANNEL = _proto_channel(TOPIC_EVENTS, fg.Log)


def mirror_topic(site: str, stream: str) -> str:
    """The JSON mirror of a site's stream (or ``status``): ``/<site>/<stream>/json``."""
    return f"/{site}/{stream}/json"


def link_topic(site: str) -> str:
    return f"/{site}/link"


# ----------------------------------------------------------------------------- small builders

def _stamp(ns: int) -> fg.Timestamp:
    return fg.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _vec(p) -> fg.Vector3:
    return fg.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _point(p) -> fg.Point3:
    return fg.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _quat(rotation: Rotation) -> fg.Quaternion:
    x, y, z, w = rotation.as_quat()
    return fg.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _pose(position_m, rotation: Rotation) -> fg.Pose:
    return fg.Pose(position=_vec(position_m), orientation=_quat(rotation))


def _colour(rgb, alpha: float = 1.0) -> fg.Color:
    return fg.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=alpha)


def _x_towards(direction) -> Rotation:
    """The rotation turning +x onto ``direction`` (unit, 3,) by the shortest arc (roll undefined: none)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    axis = np.cross([1.0, 0.0, 0.0], d)
    s, c = float(np.linalg.norm(axis)), float(d[0])
    if s < 1e-12:
        return Rotation.identity() if c > 0 else Rotation.from_rotvec([0.0, 0.0, math.pi])
    return Rotation.from_rotvec(axis / s * math.atan2(s, c))


def _cube(position_m, rotation: Rotation, size_cm, rgb, alpha: float = 1.0) -> fg.CubePrimitive:
    return fg.CubePrimitive(pose=_pose(position_m, rotation), size=_vec(np.asarray(size_cm) * CM),
                            color=_colour(rgb, alpha))


def _update(entities: list[fg.SceneEntity]) -> bytes:
    return fg.SceneUpdate(entities=entities).encode()


class RateGate:
    """True at most ``max_hz`` times a second of log time (None: always)."""

    def __init__(self, max_hz: float | None):
        self._period_ns = 0 if not max_hz else int(1e9 / max_hz)
        self._next: dict[str, int] = {}

    def open(self, key: str, ns: int) -> bool:
        if self._period_ns == 0:
            return True
        if ns < self._next.get(key, 0):
            return False
        self._next[key] = ns + self._period_ns
        return True


# ----------------------------------------------------------------------------- the scene

class FoxgloveScene:
    """Telecath messages -> Foxglove messages (see the module docstring); keeps the tip paths.

    ``json_max_hz``: at most this many JSON mirror messages per topic and second (None: every one,
    as recordings keep them); the scene's own rates are fixed (``PATHS_MAX_HZ``, ``TIP_MAX_HZ``,
    the follower's 30 Hz shape and 50 Hz state). ``kinematics``: the catheter's
    (:class:`sim.catheter.kinematics.CatheterKinematics`, default parameters if None).
    """

    def __init__(self, json_max_hz: float | None = None, kinematics=None):
        from sim.catheter.kinematics import CatheterKinematics

        self.kinematics = kinematics or CatheterKinematics()
        frame = self.kinematics.frame
        self._axis = np.asarray(frame.insertion_axis, dtype=float) / np.linalg.norm(frame.insertion_axis)
        self._origin_cm = np.asarray(frame.origin_cm, dtype=float)
        self._length_cm = 100.0 * self.kinematics.params.length_m
        self._upright = Rotation.from_matrix(frame.base_rotation(0.0))  # the base frame at R = 0
        self._json_gate = RateGate(json_max_hz)
        self._tip_gate = RateGate(TIP_MAX_HZ)
        self._paths_gate = RateGate(PATHS_MAX_HZ)
        self._path_gate = RateGate(PATH_RATE_HZ)
        n = int(PATH_SECONDS * PATH_RATE_HZ)
        self.measured_path_cm: deque = deque(maxlen=n)
        self.desired_path_cm: deque = deque(maxlen=n)
        self._json_channels: dict[str, ChannelSpec] = {}
        self._feeder = None

    # -- inputs

    def sample(self, site: str, stream: str, message, log_ns: int) -> list[FoxgloveMessage]:
        """Foxglove messages for one decoded stream message received at ``log_ns`` (ns, UNIX epoch)."""
        out = self._mirror(mirror_topic(site, stream), message, log_ns)
        if isinstance(message, CatheterShape):
            out.append(FoxgloveMessage(CATHETER_CHANNEL, self.catheter_update(message, log_ns), log_ns))
        elif isinstance(message, TipState):
            out += self._tip(message, log_ns)
        elif isinstance(message, FollowerState):
            out += self._state(message, log_ns)
        elif isinstance(message, Transition):
            out.append(FoxgloveMessage(EVENTS_CHANNEL, self.log_entry(message, log_ns), log_ns))
        return out

    def status(self, status: FollowerStatus | MasterStatus, log_ns: int) -> list[FoxgloveMessage]:
        """The status snapshot's mirror and its :class:`LinkMetrics`."""
        site = "master" if isinstance(status, MasterStatus) else "follower"
        out = self._mirror(mirror_topic(site, "status"), status, log_ns)
        out += self._mirror(link_topic(site), link_metrics(site, status), log_ns)
        return out

    # -- JSON mirrors

    def _mirror(self, topic: str, message, log_ns: int) -> list[FoxgloveMessage]:
        if not self._json_gate.open(topic, log_ns):
            return []
        channel = self._json_channels.get(topic)
        if channel is None:
            channel = self._json_channels[topic] = json_channel(topic, type(message))
        return [FoxgloveMessage(channel, msgspec.json.encode(message), log_ns)]

    # -- scene parts

    def catheter_update(self, shape: CatheterShape, log_ns: int) -> bytes:
        """The centerline as a line strip (and the wall, if any) in the world frame."""
        points = [_point(np.asarray(p) * CM) for p in shape.points_cm]
        line = fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineStrip, thickness=CATHETER_DIAMETER_M,
                                points=points, color=_colour((0.95, 0.45, 0.1)))
        tip = fg.SpherePrimitive(pose=_pose(np.asarray(shape.points_cm[-1]) * CM, Rotation.identity()),
                                 size=_vec([CATHETER_DIAMETER_M * 1.6] * 3), color=_colour((0.9, 0.1, 0.1)))
        stamp = _stamp(log_ns)
        entities = [fg.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="catheter", lines=[line],
                                   spheres=[tip],
                                   metadata=[fg.KeyValuePair(key="source", value=shape.source),
                                             fg.KeyValuePair(key="nodes", value=str(len(points)))])]
        if shape.wall_T_mm is not None:
            # the wall stops the straight tip at T = wall_T_mm (sim.tissue.TissueWall)
            centre = self._origin_cm + (0.1 * shape.wall_T_mm + self._length_cm) * self._axis
            wall = _cube(centre * CM, self._base_rotation(0.0), WALL_SIZE_CM, (0.8, 0.3, 0.4), 0.35)
            entities.append(fg.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="wall", cubes=[wall]))
        return _update(entities)

    def _tip(self, tip: TipState, log_ns: int) -> list[FoxgloveMessage]:
        if self._path_gate.open("measured", log_ns):
            self.measured_path_cm.append(tip.position_cm)
        if not self._tip_gate.open("tip", log_ns):
            return []
        position_m = np.asarray(tip.position_cm) * CM
        rotation = _x_towards(tip.direction)
        stamp = _stamp(log_ns)
        transform = fg.FrameTransform(timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=TIP_FRAME,
                                      translation=_vec(position_m), rotation=_quat(rotation))
        pose = fg.PoseInFrame(timestamp=stamp, frame_id=WORLD_FRAME, pose=_pose(position_m, rotation))
        return [FoxgloveMessage(TF_CHANNEL, fg.FrameTransforms(transforms=[transform]).encode(), log_ns),
                FoxgloveMessage(TIP_MEASURED_CHANNEL, pose.encode(), log_ns)] + self._paths(log_ns)

    def _state(self, state: FollowerState, log_ns: int) -> list[FoxgloveMessage]:
        c = state.commanded
        desired = self.kinematics.ideal_forward(c.T_mm, c.R_deg, c.B_deg)
        if self._path_gate.open("desired", log_ns):
            self.desired_path_cm.append(tuple(float(v) for v in desired.position_cm))
        stamp = _stamp(log_ns)
        desired_pose = fg.PoseInFrame(timestamp=stamp, frame_id=WORLD_FRAME,
                                      pose=_pose(desired.position_cm * CM, _x_towards(desired.direction)))
        self._feeder = state.feeder
        return [FoxgloveMessage(TF_CHANNEL, self.frames(state, log_ns), log_ns),
                FoxgloveMessage(TIP_DESIRED_CHANNEL, desired_pose.encode(), log_ns),
                FoxgloveMessage(MECHANISM_CHANNEL, self.mechanism_update(state, log_ns), log_ns)] + self._paths(log_ns)

    def _base_rotation(self, rotation_deg: float) -> Rotation:
        """= FollowerFrame.base_rotation(R): the roll R about the insertion axis after the base frame at 0."""
        return Rotation.from_rotvec(math.radians(rotation_deg) * self._axis) * self._upright

    def _handler_centre_cm(self, translation_mm: float) -> np.ndarray:
        behind = FEEDER_LENGTH_CM + HANDLER_GAP_CM + HANDLER_SIZE_CM[0] / 2
        return self._origin_cm + (0.1 * translation_mm - behind) * self._axis

    def frames(self, state: FollowerState, log_ns: int) -> bytes:
        """world -> catheter_base and world -> handler at the measured joints (FrameTransforms)."""
        m = state.measured
        stamp = _stamp(log_ns)
        roll = self._base_rotation(m.R_deg)
        base = self._origin_cm + 0.1 * m.T_mm * self._axis
        return fg.FrameTransforms(transforms=[
            fg.FrameTransform(timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=BASE_FRAME,
                              translation=_vec(base * CM), rotation=_quat(roll)),
            fg.FrameTransform(timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=HANDLER_FRAME,
                              translation=_vec(self._handler_centre_cm(m.T_mm) * CM), rotation=_quat(roll)),
        ]).encode()

    def mechanism_update(self, state: FollowerState, log_ns: int) -> bytes:
        """Handler (moves with T, turns with R), feeder with cart and forward grippers, the shaft."""
        m = state.measured
        stamp = _stamp(log_ns)
        upright = self._base_rotation(0.0)
        handler_size = (HANDLER_SIZE_CM[1], HANDLER_SIZE_CM[2], HANDLER_SIZE_CM[0])  # base frame: z along the axis
        handler = fg.SceneEntity(timestamp=stamp, frame_id=HANDLER_FRAME, id="handler", cubes=[
            fg.CubePrimitive(pose=_pose((0, 0, 0), Rotation.identity()), size=_vec(np.asarray(handler_size) * CM),
                             color=_colour((0.3, 0.45, 0.8), 0.8))])
        feeder_centre = self._origin_cm - FEEDER_LENGTH_CM / 2 * self._axis
        cubes = [_cube(feeder_centre * CM, upright, (*FEEDER_SIZE_CM, FEEDER_LENGTH_CM), (0.5, 0.5, 0.55), 0.35)]
        feeder = state.feeder
        if feeder is not None:
            rear = self._origin_cm - FEEDER_LENGTH_CM * self._axis
            grippers = ((rear + (0.1 * feeder.cart_mm + GRIPPER_SIZE_CM[0] / 2) * self._axis, feeder.cart_gripper),
                        (self._origin_cm - GRIPPER_SIZE_CM[0] / 2 * self._axis, feeder.forward_gripper))
            size = (GRIPPER_SIZE_CM[1], GRIPPER_SIZE_CM[2], GRIPPER_SIZE_CM[0])
            for centre, grip in grippers:
                cubes.append(_cube(centre * CM, upright, size, _GRIP_COLOURS.get(grip, (0.6, 0.6, 0.6))))
        handler_front = self._handler_centre_cm(m.T_mm) + HANDLER_SIZE_CM[0] / 2 * self._axis
        base = self._origin_cm + 0.1 * m.T_mm * self._axis
        shaft = fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineStrip, thickness=CATHETER_DIAMETER_M,
                                 points=[_point(handler_front * CM), _point(base * CM)],
                                 color=_colour((0.85, 0.85, 0.85)))
        return _update([handler, fg.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="feeder", cubes=cubes,
                                                lines=[shaft])])

    def _paths(self, log_ns: int) -> list[FoxgloveMessage]:
        if not self._paths_gate.open("paths", log_ns):
            return []
        return [FoxgloveMessage(PATHS_CHANNEL, self.paths_update(log_ns), log_ns)]

    def paths_update(self, log_ns: int) -> bytes:
        """The desired (green) and measured (orange) tip paths of the last ``PATH_SECONDS``."""
        stamp = _stamp(log_ns)
        entities = []
        for name, path, rgb in (("desired_path", self.desired_path_cm, (0.2, 0.8, 0.3)),
                                ("measured_path", self.measured_path_cm, (0.95, 0.55, 0.1))):
            line = fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                                    points=[_point(np.asarray(p) * CM) for p in path], color=_colour(rgb))
            entities.append(fg.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id=name, lines=[line]))
        return _update(entities)

    def log_entry(self, event: Transition, log_ns: int) -> bytes:
        """A mode transition as a Foxglove log line (HOLD and lost followers warn, FAULT is an error)."""
        level = _LOG_LEVEL.get(event.to_mode, fg.LogLevel.Info)
        text = f"{event.from_mode} -> {event.to_mode}: {event.reason} (epoch {event.engage_epoch})"
        return fg.Log(timestamp=_stamp(log_ns), level=level, message=text, name=event.site).encode()


def link_metrics(site: str, status: FollowerStatus | MasterStatus) -> LinkMetrics:
    return LinkMetrics(site=site, t=status.t, rtt_p50_ms=status.rtt_ms.p50, rtt_p95_ms=status.rtt_ms.p95,
                       rtt_max_ms=status.rtt_ms.max,
                       loss={name.replace("/", "_"): s.loss for name, s in status.link.items()},
                       loop_jitter_p99_us=status.loop.period_jitter_p99_us, overruns=status.loop.overruns)
