"""The mechanism device: fault paths to HOLD, hold/resume, reporting, and its place in the follower site."""

import msgspec
import pytest

from follower_site import sequencer as seq
from follower_site.device import FollowerDevice, GripState, MechanismReporting
from follower_site.mcu_sim import McuSim
from follower_site.mechanism_device import FAULT_LOG_KEPT, SIM_START, MechanismConfig, MechanismFollowerDevice
from telecath.core.joints import Joints
from telecath.core.messages import FollowerState, Mode, decoder_for, encode


def device(stroke_mm: float = 20.0) -> MechanismFollowerDevice:
    config = MechanismConfig(stroke_mm=stroke_mm)
    dev = MechanismFollowerDevice(config, McuSim(config.mcu_config(), initial=SIM_START))
    dev.home()
    return dev


class Clock:
    def __init__(self, dev):
        self.dev, self.t = dev, 0.0
        self.min_holding = 2

    def run(self, duration: float, setpoint: Joints | None = None, until=None) -> None:
        end = self.t + duration
        while self.t < end - 1e-12:
            self.t += 0.001
            if setpoint is not None:
                self.dev.servo_jp(setpoint)
            self.dev.update(self.t)
            self.dev.write(self.t)
            self.min_holding = min(self.min_holding, sum(self.dev.mcu.truth().holding))
            if until is not None and until(self.dev):
                return


def in_phase(phase):
    return lambda dev: dev.state.phase == phase


def assert_held_with_forward_closed(dev: MechanismFollowerDevice, clock: Clock, fault: str) -> None:
    assert dev.state.phase == seq.Phase.HOLD
    assert dev.faults() == [fault]
    assert dev.feeder_summary()["faults"][0]["fault"] == fault
    assert dev.state.grip_cmd[1] is True  # forward gripper commanded closed
    before = dev.measured_js()
    clock.run(0.5, Joints(dev.measured_js().T_mm + 5.0, 0, 0))  # setpoints are ignored in HOLD
    moved = dev.measured_js() - before
    assert abs(moved.T_mm) < 0.5  # braking distance at most: (30 mm/s)² / (2 × 1000 mm/s²) = 0.45 mm
    assert clock.min_holding >= 1


def test_implements_the_protocols():
    dev = device()
    assert isinstance(dev, FollowerDevice) and isinstance(dev, MechanismReporting)
    assert dev.feeder_status()["phase"] == "FORWARD_HOLD"
    assert dev.feeder_status()["forward_gripper"] == "CLOSED"


def test_an_unhomed_device_ignores_setpoints():
    config = MechanismConfig()
    dev = MechanismFollowerDevice(config, McuSim(config.mcu_config(), initial=SIM_START))
    dev.servo_jp(Joints(10.0, 0, 0))
    for t in (0.0, 0.1):
        dev.update(t)
        dev.write(t)
    assert dev.faults() == ["not_homed"] and dev.setpoint_js() == Joints.ZERO


def test_homing_failure_is_reported():
    config = MechanismConfig()
    mcu = McuSim(config.mcu_config(), initial=(10.0, 0, 0, 0, 0))
    mcu.stall_drive("cart_T")
    with pytest.raises(RuntimeError, match="homing_timeout:SEEK_SWITCHES"):
        MechanismFollowerDevice(config, mcu).home(timeout_s=50.0)


def test_limit_switch_holds_with_the_forward_gripper_closed():
    dev = device()
    clock = Clock(dev)
    clock.run(2.0, Joints(15.0, 0, 0), until=lambda d: d.measured_js().T_mm > 5.0)
    assert dev.state.phase == seq.Phase.DRIVE
    dev.mcu.force_switch("handler_front")
    clock.run(0.01, Joints(15.0, 0, 0))
    assert_held_with_forward_closed(dev, clock, "limit:handler_front")
    clock.run(0.5)
    assert dev.reading.grippers[1] == GripState.CLOSED


@pytest.mark.parametrize("jammed", ["cart", "forward"])
def test_a_gripper_that_does_not_confirm_times_out(jammed):
    """Cart jammed open: it never closes. Forward jammed closed: it never opens (the cart keeps holding)."""
    dev = device()
    dev.mcu.jam_gripper(jammed)
    clock = Clock(dev)
    clock.run(1.5, Joints(5.0, 0, 0), until=lambda d: d.faults())
    assert_held_with_forward_closed(dev, clock, f"gripper_timeout:{jammed}")
    assert dev.measured_js().T_mm == pytest.approx(0.0, abs=0.002)  # the handler never moved
    if jammed == "forward":
        assert dev.reading.grippers[0] == GripState.CLOSED  # HOLD never opens a gripper


def test_forward_gripper_that_never_closes_at_the_stroke_end_times_out():
    dev = device(stroke_mm=5.0)
    clock = Clock(dev)
    clock.run(2.0, Joints(12.0, 0, 0), until=in_phase(seq.Phase.DRIVE))
    dev.mcu.jam_gripper("forward")  # jammed open
    clock.run(3.0, Joints(12.0, 0, 0), until=lambda d: d.faults())
    assert dev.faults() == ["gripper_timeout:forward"]
    assert dev.reading.grippers[0] == GripState.CLOSED  # the cart still holds: the shaft is never let go
    assert clock.min_holding >= 1


def test_a_stalled_cart_is_a_translation_desync():
    dev = device()
    clock = Clock(dev)
    clock.run(2.0, Joints(15.0, 0, 0), until=lambda d: d.measured_js().T_mm > 2.0)
    dev.mcu.stall_drive("cart_T")
    clock.run(0.5, Joints(15.0, 0, 0), until=lambda d: d.faults())
    assert_held_with_forward_closed(dev, clock, "desync:translation")
    assert abs(dev.mcu.truth().strain_mm) < 0.8  # caught at 0.3 mm; the handler brakes within 0.45 mm


def test_a_stepper_losing_steps_is_a_translation_desync():
    dev = device()
    clock = Clock(dev)
    clock.run(0.2)
    dev.mcu.slip_encoder("handler_T", 0.5)
    clock.run(0.01, Joints(0.0, 0, 0))
    assert dev.faults() == ["desync:translation"]


def test_a_stalled_feeder_rotation_is_a_rotation_desync():
    dev = device()
    dev.mcu.stall_drive("feeder_R")
    clock = Clock(dev)
    clock.run(2.0, Joints(0.0, 30.0, 0), until=lambda d: d.faults())
    assert_held_with_forward_closed(dev, clock, "desync:rotation")
    assert abs(dev.mcu.truth().twist_deg) < 3.0


def test_a_cart_that_does_not_return_times_out():
    dev = device(stroke_mm=5.0)
    clock = Clock(dev)
    clock.run(3.0, Joints(12.0, 0, 0), until=in_phase(seq.Phase.CART_RETURN))
    dev.mcu.stall_drive("cart_T")
    clock.run(5.0, Joints(12.0, 0, 0), until=lambda d: d.faults())
    assert dev.faults() == ["cart_return_timeout"]
    limit = seq._cart_return_timeout(dev.state, dev.seq_config)
    assert dev.state.since - dev.feeder_summary()["faults"][0]["t"] <= 0.01
    assert limit == pytest.approx(5.0 / 40.0 + 0.04 + 1.0)


def test_hold_then_resume_carries_on_from_where_it_stopped():
    dev = device()
    clock = Clock(dev)
    clock.run(2.0, Joints(15.0, 0, 0), until=lambda d: d.measured_js().T_mm > 5.0)
    dev.hold()  # e.g. clutch or watchdog
    assert dev.state.phase == seq.Phase.HOLD and dev.faults() == []
    clock.run(0.3)
    stopped = dev.measured_js().T_mm
    assert dev.setpoint_js().T_mm == pytest.approx(stopped, abs=0.01)  # it reports where it stopped
    dev.resume()
    clock.run(3.0, Joints(stopped + 3.0, 0, 0))
    assert dev.measured_js().T_mm == pytest.approx(stopped + 3.0, abs=0.01)
    assert clock.min_holding >= 1


def test_resume_clears_faults_but_a_persistent_one_comes_back():
    dev = device()
    clock = Clock(dev)
    dev.mcu.force_switch("cart_rear")
    clock.run(0.01)
    assert dev.faults() == ["limit:cart_rear"]
    dev.resume()
    assert dev.faults() == []
    clock.run(0.01)
    assert dev.faults() == ["limit:cart_rear"]
    dev.mcu.force_switch("cart_rear", None)
    dev.resume()
    clock.run(1.0)
    assert dev.faults() == [] and dev.state.phase == seq.Phase.FORWARD_HOLD


def test_feeder_status_travels_in_the_follower_state():
    from follower_site.site import FollowerSite

    dev = device()
    Clock(dev).run(0.5, Joints(3.0, 0, 0))
    site = FollowerSite.__new__(FollowerSite)  # only the reporting helper, no Zenoh session
    site._mechanism = dev
    feeder = site._feeder_state()
    state = FollowerState(session_id="", seq=1, t_send=0.0, mode=Mode.ENGAGED, measured=Joints.ZERO, commanded=Joints.ZERO,
                          feeder=feeder)
    decoded = decoder_for("state").decode(encode(state))
    assert decoded.feeder.phase == dev.state.phase.value == "DRIVE"
    # 3 mm into the 20 mm stroke the cart drives the shaft: its gripper closed, the forward one open
    assert (decoded.feeder.cart_gripper, decoded.feeder.forward_gripper) == ("CLOSED", "OPEN")
    assert (decoded.feeder.cart_gripper, decoded.feeder.forward_gripper) == tuple(g.value for g in dev.reading.grippers)
    assert decoded.feeder == feeder
    # an old reader without the field still decodes the message
    assert msgspec.msgpack.decode(encode(state))["feeder"]["strokes"] == 1


@pytest.mark.parametrize("phase", [seq.Phase.CART_CLOSING, seq.Phase.FORWARD_OPENING, seq.Phase.DRIVE,
                                   seq.Phase.CART_RETURN])
@pytest.mark.parametrize("stall_s", [0.3, 0.6, 1.5])
def test_a_host_stall_in_any_phase_is_no_mechanism_fault(phase, stall_s):
    """A busy host (CI under load) skips ticks: the board runs on alone, its grippers keep moving, and
    when the host is back nothing has timed out or slipped out of sync (it once HOLD-ed the demo)."""
    dev = device(stroke_mm=10.0)
    clock = Clock(dev)
    clock.run(10.0, Joints(30.0, 20.0, 0), until=in_phase(phase))
    assert dev.state.phase == phase
    clock.t += stall_s  # no host tick for stall_s
    clock.run(6.0, Joints(30.0, 20.0, 0))
    assert dev.faults() == [] and dev.state.phase != seq.Phase.HOLD
    assert dev.measured_js().T_mm == pytest.approx(30.0, abs=0.05)
    assert clock.min_holding >= 1  # the shaft was held throughout


def test_the_fault_log_keeps_the_newest_and_counts_them_all():
    dev = device()
    for k in range(3 * FAULT_LOG_KEPT):
        dev._log_fault(float(k), f"limit:test{k}")
    totals = dev.feeder_summary()
    assert len(totals["faults"]) == FAULT_LOG_KEPT and totals["fault_count"] == 3 * FAULT_LOG_KEPT
    assert totals["faults"][-1]["fault"] == f"limit:test{3 * FAULT_LOG_KEPT - 1}"


def test_the_cart_and_the_handler_must_brake_alike_after_a_host_stall():
    """While both grip the shaft, a stalled host's board brakes the cart's and the handler's targets
    at their own rates: different rates would pull the shaft apart, so the config refuses them."""
    with pytest.raises(ValueError, match="cart_accel"):
        MechanismConfig(sequencer=seq.SequencerConfig(cart_accel=500.0))
    assert MechanismConfig(sequencer=seq.SequencerConfig(cart_accel=1000.0)).mcu_config().stale_decel[3] == 1000.0
