"""Kinect v1 motor, LED and accelerometer over USB, against a fake pyusb device that
records every control transfer (no real device, no global patching of pyusb)."""

from __future__ import annotations

import errno
import math
from array import array

import numpy as np
import pytest
import usb.core

from capture.motor import (
    LED,
    MOTOR_PRODUCT_ID,
    VENDOR_ID,
    KinectError,
    KinectMotor,
    KinectNotFoundError,
    KinectPermissionError,
    KinectV1Sensor,
    TiltRangeError,
    encode_state,
    parse_state,
    tilt_request_value,
)


class FakeMotorDevice:
    """Answers like a model 1414 motor; records (bmRequestType, bRequest, wValue,
    wIndex, data_or_wLength, timeout) of every transfer."""

    def __init__(self, state: bytes = encode_state((0, -819, 0), 0, 0), ready: int = 0x22, error=None):
        self.state, self.ready, self.error = state, ready, error
        self.transfers: list[tuple] = []

    def ctrl_transfer(self, bmRequestType, bRequest, wValue=0, wIndex=0, data_or_wLength=None, timeout=None):
        self.transfers.append((bmRequestType, bRequest, wValue, wIndex, data_or_wLength, timeout))
        if self.error is not None:
            raise self.error
        if bmRequestType & 0x80:  # device to host
            if bRequest == 0x10:
                return array("B", [self.ready])
            if bRequest == 0x32:
                return array("B", self.state)
            raise AssertionError(f"unexpected IN request {bRequest:#x}")
        return 0


def _sent(dev):
    return [t[:5] for t in dev.transfers]


def test_set_tilt_transfers_are_byte_exact():
    dev = FakeMotorDevice()
    m = KinectMotor(dev, timeout_ms=500)
    assert m.set_tilt_degrees(10) == 10
    assert m.set_tilt_degrees(-27) == -27
    assert m.set_tilt_degrees(-13.3) == -13.5  # half-degree steps
    assert m.set_tilt_degrees(29.0) == 27  # clamped to +-27
    assert m.set_tilt_degrees(-31.0) == -27  # libfreenect's hard limit is still accepted
    assert _sent(dev) == [
        (0x40, 0x31, 20, 0x0000, b""),
        (0x40, 0x31, 0xFFCA, 0x0000, b""),  # int16(-54) as the unsigned 16-bit wValue
        (0x40, 0x31, 0xFFE5, 0x0000, b""),  # int16(-27)
        (0x40, 0x31, 54, 0x0000, b""),
        (0x40, 0x31, 0xFFCA, 0x0000, b""),
    ]
    assert all(t[5] == 500 for t in dev.transfers)
    assert tilt_request_value(-27) == 65482 and tilt_request_value(0) == 0


def test_tilt_beyond_31_degrees_is_refused_without_a_transfer():
    dev = FakeMotorDevice()
    m = KinectMotor(dev)
    for bad in (31.5, -40, float("nan")):
        with pytest.raises(TiltRangeError, match="31 degree|not a number"):
            m.set_tilt_degrees(bad)
    with pytest.raises(TiltRangeError):
        m.set_tilt(math.radians(35))
    assert dev.transfers == []
    assert m.set_tilt(math.radians(5)) == pytest.approx(math.radians(5))
    assert _sent(dev) == [(0x40, 0x31, 10, 0, b"")]


def test_led_transfers():
    dev = FakeMotorDevice()
    m = KinectMotor(dev)
    for opt in LED:
        m.set_led(opt)
    assert _sent(dev) == [(0x40, 0x06, int(o), 0x0000, b"") for o in LED]
    with pytest.raises(ValueError, match="0..6"):
        m.set_led(7)
    assert len(dev.transfers) == len(LED)


def test_read_state_decodes_accelerometer_tilt_and_status():
    # pitched up 20 degrees, moving: gravity in the SDK's axes (x left, y up, z forward)
    # is (0, -cos, -sin) g: it points down and a little backwards
    a = math.radians(20)
    counts = (0, round(-819 * math.cos(a)), round(-819 * math.sin(a)))
    dev = FakeMotorDevice(state=encode_state(counts, 40, 4))
    state = KinectMotor(dev).read_state()
    assert _sent(dev) == [(0xC0, 0x32, 0x0000, 0x0000, 10)]
    assert state.accel_counts == counts
    assert state.tilt == pytest.approx(math.radians(20))
    assert state.status == 4 and state.status_name == "moving"
    assert np.allclose(state.accel_device, np.array(counts) / 819 * 9.80665)
    assert np.linalg.norm(state.accel) == pytest.approx(9.80665, rel=2e-3)
    assert math.degrees(state.tilt_from_accel) == pytest.approx(20, abs=0.1)
    level = parse_state(encode_state((0, -819, 0), 0, 0))
    assert np.allclose(level.accel, [0, 9.80665, 0])  # camera frame: gravity points down (+y)
    assert level.status_name == "stopped" and parse_state(encode_state((0, 0, 0), 0, 1)).status_name == "limit"
    assert parse_state(encode_state((0, 0, 0), -128, 4)).tilt is None
    # big-endian int16 in bytes 2-7, int8 half-degrees in byte 8
    raw = bytes([0, 0, 0x01, 0x02, 0xFC, 0xCD, 0x00, 0x10, 0xF6, 0x00])
    s = parse_state(raw)
    assert s.accel_counts == (258, -819, 16) and math.degrees(s.tilt) == -5.0
    with pytest.raises(KinectError, match="10 bytes"):
        parse_state(b"\x00" * 9)


def test_readiness():
    dev = FakeMotorDevice()
    assert KinectMotor(dev).ready()
    assert _sent(dev) == [(0xC0, 0x10, 0x0000, 0x0000, 1)]
    assert not KinectMotor(FakeMotorDevice(ready=0x00)).ready()


def test_open_finds_the_motor_by_vendor_and_product():
    dev = FakeMotorDevice()
    calls = []

    def find(**kw):
        calls.append(kw)
        return iter([dev])

    m = KinectMotor.open(find=find, backend="fake-backend")
    assert calls == [{"find_all": True, "idVendor": VENDOR_ID, "idProduct": MOTOR_PRODUCT_ID,
                      "backend": "fake-backend"}]
    assert (VENDOR_ID, MOTOR_PRODUCT_ID) == (0x045E, 0x02B0)
    assert _sent(dev) == [(0xC0, 0x10, 0, 0, 1)]  # readiness checked on open
    assert m.device is dev


def test_no_device_gives_one_clear_message():
    with pytest.raises(KinectNotFoundError) as err:
        KinectMotor.open(find=lambda **kw: iter([]))
    msg = str(err.value)
    assert "no Kinect v1 motor found (USB 045e:02b0)" in msg and "plugged in" in msg
    assert isinstance(err.value, OSError)


def test_permission_denied_gives_the_udev_hint():
    denied = usb.core.USBError("Access denied (insufficient permissions)", error_code=-3, errno=errno.EACCES)
    dev = FakeMotorDevice(error=denied)
    with pytest.raises(KinectPermissionError) as err:
        KinectMotor.open(find=lambda **kw: iter([dev]))
    msg = str(err.value)
    assert "permission denied" in msg
    assert 'SUBSYSTEM=="usb", ATTR{idVendor}=="045e"' in msg and 'MODE="0666"' in msg and "plugdev" in msg
    # the same for any request on an already opened handle
    with pytest.raises(KinectPermissionError, match="udev"):
        KinectMotor(FakeMotorDevice(error=denied)).set_tilt_degrees(0)


def test_other_usb_errors():
    gone = usb.core.USBError("No such device (it may have been disconnected)", error_code=-4,
                             errno=errno.ENODEV)
    with pytest.raises(KinectNotFoundError, match="unplugged"):
        KinectMotor(FakeMotorDevice(error=gone)).read_state()
    with pytest.raises(KinectError, match="USB error"):
        KinectMotor(FakeMotorDevice(error=usb.core.USBError("Pipe error", error_code=-9,
                                                            errno=errno.EPIPE))).set_led(1)

    def no_backend(**kw):
        raise usb.core.NoBackendError("No backend available")

    with pytest.raises(KinectError, match="libusb"):
        KinectMotor.open(find=no_backend)


def test_real_pyusb_without_a_kinect():
    """On this machine (CI: no Kinect) the real lookup fails with one of our messages."""
    try:
        found = list(usb.core.find(find_all=True, idVendor=VENDOR_ID, idProduct=MOTOR_PRODUCT_ID) or [])
    except usb.core.NoBackendError:
        found = []
    if found:
        pytest.skip("a Kinect v1 is attached")
    with pytest.raises(KinectError):
        KinectMotor.open()


def test_wait_until_stopped_polls_the_state():
    states = [encode_state((0, -819, 0), -128, 4)] * 3 + [encode_state((0, -819, 0), 20, 0)]

    class Dev(FakeMotorDevice):
        def ctrl_transfer(self, *a, **k):
            if a[1] == 0x32:
                self.state = states.pop(0)
            return super().ctrl_transfer(*a, **k)

    t = [0.0]
    m = KinectMotor(Dev())
    s = m.wait_until_stopped(clock=lambda: t[0], sleep=lambda dt: t.__setitem__(0, t[0] + dt))
    assert math.degrees(s.tilt) == 10 and t[0] == pytest.approx(0.15)
    stuck = KinectMotor(FakeMotorDevice(state=encode_state((0, 0, 0), 0, 4)))
    t[0] = 0.0
    with pytest.raises(KinectError, match="still moving"):
        stuck.wait_until_stopped(timeout=1.0, clock=lambda: t[0], sleep=lambda dt: t.__setitem__(0, t[0] + dt))


def test_live_sensor_needs_libfreenect_for_images():
    with pytest.raises(KinectError, match="freenect"):
        KinectV1Sensor(KinectMotor(FakeMotorDevice()))


def test_live_sensor_with_a_fake_freenect():
    class FakeFreenect:
        DEPTH_REGISTERED, VIDEO_RGB = 4, 0
        stopped = False

        def sync_get_depth(self, index, fmt):
            assert fmt == self.DEPTH_REGISTERED
            d = np.full((480, 640), 1500, np.uint16)
            d[:10] = 0
            return d, 123

        def sync_get_video(self, index, fmt):
            return np.full((480, 640, 3), 7, np.uint8), 124

        def sync_stop(self):
            self.stopped = True

    dev = FakeMotorDevice(state=encode_state((0, -819, 0), -10, 0))
    fn = FakeFreenect()
    clock = iter(np.arange(0, 10, 1 / 30))
    sensor = KinectV1Sensor(KinectMotor(dev), freenect=fn, clock=lambda: float(next(clock)))
    frames = [f for _, f in zip(range(3), sensor.frames(interval=0.1))]
    assert [round(f.timestamp, 3) for f in frames] == [0.0, 0.1, 0.2]
    f = frames[0]
    assert f.depth.dtype == np.float32 and f.depth[100, 100] == pytest.approx(1.5) and f.depth[0, 0] == 0
    assert math.degrees(f.tilt) == -5 and np.allclose(f.accel, [0, 9.80665, 0])
    assert sensor.motor_status == "stopped"
    sensor.set_tilt(math.radians(-27))
    assert (0x40, 0x31, 0xFFCA, 0, b"") in _sent(dev)
    sensor.close()
    assert fn.stopped and (0x40, 0x06, 1, 0, b"") in _sent(dev)
