"""The in-process scripted master reads its handle ideally, or (``count_size``) through encoder counts as
the board emulator's handle is read by the serial driver (``telecath demo --boards emulated``)."""

from master_site.haptic_device import MASTER_COUNT_SIZE
from master_site.sim_device import ScriptedMasterDevice
from sim.scripted import motion_by_name


def test_the_scripted_handle_is_read_inside_the_motions_counts_and_ideally_without_encoders():
    motion = motion_by_name("sweep")
    device, ideal = ScriptedMasterDevice(motion, count_size=MASTER_COUNT_SIZE), ScriptedMasterDevice(motion)
    worst, off_count = [0.0, 0.0, 0.0], 0
    for k in range(3000):
        device.update(k * 1e-3)
        ideal.update(k * 1e-3)
        truth, _ = motion(k * 1e-3)
        assert ideal.measured_js() == truth
        read, true = device.measured_js().as_tuple(), truth.as_tuple()
        for i, (q, t, c) in enumerate(zip(read, true, MASTER_COUNT_SIZE)):
            off_count += round(q / c) != round(t / c)  # a board quantizing the reading sends the motion's count
            worst[i] = max(worst[i], abs(q - t) / c)
    assert off_count == 0
    assert all(w <= 1.0 for w in worst), worst  # within its count (the raw count is up to half off)
    assert any(w > 0.2 for w in worst)  # it is not the ideal motion
    velocity = device.measured_jv().as_tuple()
    true_velocity = motion(2.999)[1].as_tuple()
    assert all(abs(v - t) <= 0.2 * abs(t) + 2.0 for v, t in zip(velocity, true_velocity)), (velocity, true_velocity)
