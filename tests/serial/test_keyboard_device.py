"""Keyboard teleoperation: keys move the handle within the speed limits; the pedal lets go when keys stop."""

from __future__ import annotations

import os
import time
import tty

import pytest

from master_site.keyboard_device import PEDAL_RELEASE_S, KeyboardHandle, KeyboardMasterDevice
from telecath.core.joints import JointLimits


def test_keys_move_the_handle_rate_limited_and_the_pedal_releases():
    limits = JointLimits()
    h = KeyboardHandle(limits)
    for k in range(4):
        h.key("w", 0.01 * k)
    h.key("d", 0.05)
    assert h.pedal(0.1) and not h.pedal(0.05 + PEDAL_RELEASE_S + 0.01)
    t, prev = 0.0, list(h.q)
    while t < 1.0:
        t += 0.001
        h.update(t)
        for i, vmax in enumerate(limits.max_speed.as_tuple()):
            assert abs(h.q[i] - prev[i]) <= vmax * 0.001 + 1e-12
        prev = list(h.q)
    assert h.q[0] == pytest.approx(2.0) and h.q[1] == pytest.approx(2.0) and h.q[2] == 0.0


def test_scale_keys_change_the_step():
    h = KeyboardHandle()
    h.key("+", 0.0)
    h.key("e", 0.0)
    h.key("-", 0.0)
    h.key("-", 0.0)
    h.key("q", 0.0)
    assert h.target[2] == pytest.approx(2.0 * 2 - 2.0 * 0.5)
    h.key("x", 5.0)  # not a key: the pedal does not wake
    assert not h.pedal(5.1)


def test_the_device_reads_keys_from_a_terminal_and_restores_it():
    master, slave = os.openpty()
    try:
        before = tty.tcgetattr(slave)
        device = KeyboardMasterDevice(slave)
        os.write(master, b"ww")
        deadline = time.monotonic() + 5.0
        while device.handle.target[0] < 1.0 and time.monotonic() < deadline:
            device.update(time.monotonic())
            time.sleep(0.005)
        assert device.handle.target[0] == pytest.approx(1.0)
        assert device.pedal_pressed()
        device.close()
        assert tty.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)
