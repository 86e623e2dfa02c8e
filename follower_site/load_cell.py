"""What the follower's mechanism senses: a load cell at the feeder's gripping point and a torque
estimate at the handler, each a sensor model (range, resolution, noise, bandwidth) over the true
force.

The insertion force is read by a miniature six-axis force/torque transducer, the **ATI Nano17**
(SI-12-0.12 calibration; 17 mm across, 9.4 g), under the feeder's gripper carriage: its Fz reads
the axial shaft force where the shaft is gripped. From ATI's Nano17 specification: Fz range
±17 N, resolution 1/320 N (3.1 mN, with ATI's 16-bit acquisition); Tz range ±120 N·mm,
resolution 1/64 N·mm. Its mechanical resonance (Fz 7.2 kHz) is far above the loop, so the
bandwidth is the acquisition's digital low-pass, 500 Hz here; the noise is taken as half a
resolution count RMS (ATI defines resolution as the smallest change detectable over noise).

The handler's torques (rotation, knob) are *estimates* from the drives' motor currents
through their gearboxes: coarse and slow. Assumed (no datasheet: the N20 motors have no torque
sensor): 0.02 mN·m RMS noise, 0.01 mN·m resolution, 20 Hz bandwidth, ±100 mN·m range.

All sensors are pure state machines over a seeded generator (reproducible lockstep runs).
Units: T in N, R and B in mN·m (``telecath.core.joints.Forces``).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from telecath.core.joints import Forces


@dataclass(frozen=True)
class SensorSpec:
    """One axis of a force or torque sensor: range (±), resolution (quantum), noise RMS and the
    -3 dB bandwidth of its first-order low-pass (Hz), in the axis' unit (N or mN·m)."""

    name: str
    range_: float
    resolution: float
    noise_rms: float
    bandwidth_hz: float

    def __post_init__(self) -> None:
        for attr in ("range_", "bandwidth_hz"):
            value = getattr(self, attr)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{self.name}: {attr} must be > 0, got {value!r}")
        for attr in ("resolution", "noise_rms"):
            value = getattr(self, attr)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{self.name}: {attr} must be >= 0, got {value!r}")


NANO17_FZ = SensorSpec("ATI Nano17 Fz (SI-12-0.12)", range_=17.0, resolution=1.0 / 320.0,
                       noise_rms=0.5 / 320.0, bandwidth_hz=500.0)
HANDLER_TORQUE_ESTIMATE = SensorSpec("handler torque estimate (motor current)", range_=100.0, resolution=0.01,
                                     noise_rms=0.02, bandwidth_hz=20.0)


class SensorAxis:
    """Filter -> noise -> saturate -> quantize, sampled at each :meth:`read`."""

    def __init__(self, spec: SensorSpec, rng: random.Random):
        self.spec = spec
        self._rng = rng
        self._filtered: float | None = None
        self._last_t: float | None = None

    def read(self, now: float, true_value: float) -> float:
        spec = self.spec
        if self._filtered is None or self._last_t is None:
            self._filtered = true_value
        else:
            dt = max(0.0, now - self._last_t)
            self._filtered += (true_value - self._filtered) * (1.0 - math.exp(-2.0 * math.pi * spec.bandwidth_hz * dt))
        self._last_t = now
        value = self._filtered + (self._rng.gauss(0.0, spec.noise_rms) if spec.noise_rms > 0 else 0.0)
        value = max(-spec.range_, min(spec.range_, value))
        if spec.resolution > 0:
            value = round(value / spec.resolution) * spec.resolution
        return value


@dataclass(frozen=True)
class SensingConfig:
    """The follower's force sensors, one spec per DOF (T, R, B)."""

    insertion: SensorSpec = NANO17_FZ
    rotation: SensorSpec = HANDLER_TORQUE_ESTIMATE
    knob: SensorSpec = HANDLER_TORQUE_ESTIMATE
    seed: int = 0

    def describe(self) -> dict:
        return {axis: {"sensor": s.name, "range": s.range_, "resolution": s.resolution, "noise_rms": s.noise_rms,
                       "bandwidth_hz": s.bandwidth_hz}
                for axis, s in (("T", self.insertion), ("R", self.rotation), ("B", self.knob))}


@dataclass
class ForceSensors:
    """The three sensed axes: ``sense(now, true) -> Forces`` once per tick."""

    config: SensingConfig = field(default_factory=SensingConfig)

    def __post_init__(self) -> None:
        rng = random.Random(self.config.seed)
        self._axes = (SensorAxis(self.config.insertion, rng), SensorAxis(self.config.rotation, rng),
                      SensorAxis(self.config.knob, rng))

    def jump(self) -> tuple[float, float, float]:
        """The largest step between two readings that noise and quantization make, per DOF in port
        units (N, N·m): a quantum plus 6 sigma of noise."""
        return tuple((a.spec.resolution + 6.0 * a.spec.noise_rms) * scale
                     for a, scale in zip(self._axes, (1.0, 1e-3, 1e-3)))

    def sense(self, now: float, true: Forces) -> Forces:
        return Forces(*(axis.read(now, v) for axis, v in zip(self._axes, true.as_tuple())))
