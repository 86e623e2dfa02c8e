"""The catheter's centerline for observers: a small shape-source interface and its publisher.

The follower publishes the centerline of the active (bending) section, base to tip, in the
follower's world frame (cm, docs/catheter.md) on ``telecath/<s>/follower/shape`` at
``shape_hz`` (30 Hz by default), for the live view and recordings; the control loop never
waits for it. Where the centerline comes from is a :class:`ShapeSource`:

* :class:`TipMapShape` (today): the tip map's base and tip poses (from the simulated
  catheter's last step) joined by a cubic Hermite curve whose end tangents are the insertion
  axis and the tip direction, with the tangent lengths of the circular arc that bends by the
  same angle. Exact at both ends; in between it is the constant-curvature shape, which the
  rod statics' shape differs from only by the gravity sag along the section: every solved
  rod node lies within 1 mm of it (0.2 mm at 95 deg of bending, 0.75 mm at 180 deg;
  ``tests/follower_site/test_shape.py``).
* a live rod model (issue 15) gives its solved nodes instead: any object with ``node_count``,
  ``source`` and ``centerline_cm()`` plugs in with one line in ``FollowerSite``;
  :func:`rod_nodes_to_world_cm` maps rod-frame nodes (m) to the world frame (cm).

Cost on the loop thread, measured by ``benchmarks/view_cost.py``: one centerline (13 nodes)
plus its encoding and ``put`` every 33rd tick at 1 kHz.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from telecath.core.messages import CatheterShape

DEFAULT_SHAPE_HZ = 30.0
SOURCE_TIP_MAP = "tip_map"
SOURCE_ROD_MODEL = "rod_model"


class ShapeSource(Protocol):
    """Where the published centerline comes from; read on the follower's loop thread, so cheap."""

    node_count: int  # points per centerline (the model's nodes)
    source: str  # SOURCE_TIP_MAP | SOURCE_ROD_MODEL (carried in the message)

    def centerline_cm(self) -> np.ndarray | None:
        """(node_count, 3) world-frame points (cm), base to tip; None before the first model step."""


def hermite_centerline_cm(base_cm: np.ndarray, axis: np.ndarray, tip_cm: np.ndarray, direction: np.ndarray,
                          length_cm: float, nodes: int) -> np.ndarray:
    """(nodes, 3) points of the cubic Hermite curve from ``base_cm`` (tangent ``axis``) to ``tip_cm``
    (tangent ``direction``), both tangents unit vectors; tangent lengths of the circular arc of length
    ``length_cm`` that turns by the same angle (4 R tan(theta/4), which is ``length_cm`` when straight)."""
    scale = arc_tangent_length(length_cm, float(axis @ direction))
    u = np.linspace(0.0, 1.0, nodes)[:, None]
    u2, u3 = u * u, u * u * u
    return ((2 * u3 - 3 * u2 + 1) * base_cm + (u3 - 2 * u2 + u) * (scale * axis)
            + (-2 * u3 + 3 * u2) * tip_cm + (u3 - u2) * (scale * direction))


def arc_tangent_length(length_cm: float, cos_theta: float) -> float:
    """Hermite tangent length (cm) that makes the cubic follow a circular arc of ``length_cm`` turning
    by theta: 4 R tan(theta / 4) with R = length / theta; ``length_cm`` for a straight section."""
    theta = math.acos(max(-1.0, min(1.0, cos_theta)))
    return length_cm if theta < 1e-6 else 4.0 * (length_cm / theta) * math.tan(theta / 4.0)


def rod_nodes_to_world_cm(frame, translation_mm: float, rotation_deg: float, nodes_m: np.ndarray) -> np.ndarray:
    """Rod-frame node positions (n, 3) m -> world frame (n, 3) cm for the base at (T, R)
    (``frame``: :class:`sim.catheter.kinematics.FollowerFrame`, as ``pose_from_rod`` maps the tip)."""
    return frame.base_origin_cm(translation_mm) + 100.0 * (np.asarray(nodes_m) @ frame.base_rotation(rotation_deg).T)


class TipMapShape:
    """The centerline from a :class:`follower_site.catheter_sim.CatheterSim`'s last step (see module doc)."""

    source = SOURCE_TIP_MAP

    def __init__(self, catheter, node_count: int | None = None):
        from sim.catheter.rod import DEFAULT_STATIC_INTERVALS  # the statics' nodes, as the map was solved

        self.catheter = catheter
        self.node_count = int(node_count or DEFAULT_STATIC_INTERVALS + 1)
        if self.node_count < 2:
            raise ValueError(f"node_count must be >= 2, got {node_count!r}")
        kin = catheter.tip_map.kinematics
        self._frame = kin.frame
        self._axis = np.asarray(kin.frame.insertion_axis, dtype=float)
        self._axis = self._axis / np.linalg.norm(self._axis)
        self._length_cm = 100.0 * kin.params.length_m
        self._origin_cm = np.asarray(kin.frame.origin_cm, dtype=float)  # the base at T = 0
        u = np.linspace(0.0, 1.0, self.node_count)[:, None]  # Hermite basis, precomputed: (nodes, 4)
        self._basis = np.hstack([2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2])

    def centerline_cm(self) -> np.ndarray | None:
        sim = self.catheter
        if sim.steps == 0:
            return None
        base = self._origin_cm + (0.1 * sim.shaft_T_mm) * self._axis  # FollowerFrame.base_origin_cm, unchecked
        direction = np.asarray(sim.direction, dtype=float)
        scale = arc_tangent_length(self._length_cm, float(self._axis @ direction))
        ends = np.stack([base, scale * self._axis, np.asarray(sim.position_cm, dtype=float), scale * direction])
        return self._basis @ ends


class ShapePublisher:
    """The follower's ``shape`` stream (QoS like ``tip``: reliable, drops rather than blocks the loop).

    ``wall_T_mm``: where a simulated tissue wall crosses the insertion axis (follower T), carried in
    every message so that a view draws it; None without one.
    """

    def __init__(self, link, source: ShapeSource, wall_T_mm: float | None = None):
        self._pub = link.publisher("shape")
        self.key = self._pub.key
        self.source = source
        self.wall_T_mm = wall_T_mm
        self.seq = 0

    def put(self, session_id: str, now: float, measured, command_seq: int) -> bool:
        """Publish the source's centerline now; False (nothing sent) before the source has one."""
        points = self.source.centerline_cm()
        if points is None:
            return False
        self.seq += 1
        self._pub.put(CatheterShape(
            session_id=session_id, seq=self.seq, t_send=now, points_cm=points.round(4).tolist(),
            source=self.source.source, measured=measured, command_seq=command_seq, wall_T_mm=self.wall_T_mm))
        return True


def wall_of(device) -> float | None:
    """The follower T (mm) of the tissue wall a simulated contact device pushes against, else None."""
    environment = getattr(device, "environment", None)
    wall = getattr(environment, "wall", None)
    return float(wall.position_mm) if wall is not None else None
