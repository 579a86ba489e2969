"""The Kinect v1 (model 1414) motor, LED and accelerometer over USB (pyusb), and a live
Kinect v1 sensor built on it.

Protocol (libfreenect's, see ../shared/REFERENCES.md "Kinect v1 motor over USB"): the
motor is its own USB device, vendor 0x045E product 0x02B0, driven by vendor control
transfers on endpoint 0:

==========  ==============  =====  ==========================  =====  ====================
request     bmRequestType   bReq   wValue                      wIdx   data
==========  ==============  =====  ==========================  =====  ====================
readiness   0xC0 (in)       0x10   0                           0      1 byte, 0x22 = ready
set LED     0x40 (out)      0x06   option 0..6                 0      none
set tilt    0x40 (out)      0x31   int16(2 x degrees) as u16   0      none
read state  0xC0 (in)       0x32   0                           0      10 bytes
==========  ==============  =====  ==========================  =====  ====================

State bytes 2-7: accelerometer x, y, z, big-endian int16, 819 counts per g; byte 8: tilt
as int8 half-degrees (-128 while the firmware has no reading); byte 9: motor status
(0 stopped, 1 at limit, 4 moving).

Accelerometer axes: the raw counts are taken in the Kinect for Windows SDK's
accelerometer frame (x left, y up, z forward, the reading pointing along gravity: a
level sensor reads about (0, -819, 0)); :data:`DEVICE_TO_CAMERA` turns them into the
capture's camera frame (OpenCV: x right, y down, z forward). That sign convention is
the SDK's documented one and is unverified against a physical model 1414 here: if a
level device reads (0, +819, 0), flip it.

The device is injected (``KinectMotor(device)``): tests pass a fake object with the
pyusb ``ctrl_transfer`` method and check the exact transfers; ``KinectMotor.open()``
finds the real one through ``usb.core.find`` (its ``find`` and ``backend`` arguments can
be replaced too). Nothing here patches pyusb globally.
"""

from __future__ import annotations

import errno
import math
import struct
import time
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from . import noise as kn
from .recording import Frame, Intrinsics

VENDOR_ID = 0x045E
MOTOR_PRODUCT_ID = 0x02B0
CAMERA_PRODUCT_ID = 0x02AE
COUNTS_PER_G = 819.0
GRAVITY = 9.80665
TILT_LIMIT_DEG = 27.0
TILT_HARD_LIMIT_DEG = 31.0
READY = 0x22
#: Raw accelerometer axes (Kinect SDK frame: x left, y up, z forward) -> OpenCV camera.
DEVICE_TO_CAMERA = np.diag([-1.0, -1.0, 1.0])

UDEV_HINT = ('add a udev rule, e.g. /etc/udev/rules.d/51-kinect.rules containing\n'
             '  SUBSYSTEM=="usb", ATTR{idVendor}=="045e", ATTR{idProduct}=="02b0", MODE="0666"\n'
             '(or GROUP="plugdev" and add yourself to plugdev), then run '
             '"sudo udevadm control --reload-rules && sudo udevadm trigger" and replug the Kinect')


class KinectError(OSError):
    """The Kinect cannot be reached or refused a request."""


class KinectNotFoundError(KinectError):
    """No Kinect v1 motor device on the USB bus."""


class KinectPermissionError(KinectError):
    """The Kinect is there but this user may not open it (udev rule missing)."""


class TiltRangeError(ValueError):
    """A tilt request beyond +-31 degrees."""


class LED(IntEnum):
    OFF = 0
    GREEN = 1
    RED = 2
    YELLOW = 3
    BLINK_GREEN = 4
    BLINK_GREEN_ALT = 5
    BLINK_RED_YELLOW = 6


class MotorStatus(IntEnum):
    STOPPED = 0
    LIMIT = 1
    MOVING = 4


_STATUS_NAMES = {0: "stopped", 1: "limit", 4: "moving"}


@dataclass(frozen=True)
class MotorState:
    """One reading of the motor / accelerometer state.

    accel_counts: (x, y, z) raw int16 counts in the device's axes (819 per g).
    tilt: reported elevation in radians (positive up), or None when the firmware
        reports -128 (no reading, typically while moving).
    status: raw status byte (0 stopped, 1 at limit, 4 moving; others kept as is).
    raw: the 10 bytes as read.
    """

    accel_counts: tuple[int, int, int]
    tilt: float | None
    status: int
    raw: bytes

    @property
    def status_name(self) -> str:
        return _STATUS_NAMES.get(self.status, f"unknown({self.status})")

    @property
    def accel_device(self) -> np.ndarray:
        """Acceleration in m/s^2 in the device's axes (as libfreenect's mks accel)."""
        return np.array(self.accel_counts, dtype=np.float64) / COUNTS_PER_G * GRAVITY

    @property
    def accel(self) -> np.ndarray:
        """Measured gravity in the camera's OpenCV frame, m/s^2 (level: about (0, 9.8, 0))."""
        return DEVICE_TO_CAMERA @ self.accel_device

    @property
    def tilt_from_accel(self) -> float:
        """Pitch in radians from the accelerometer (independent of the motor encoder)."""
        return float(kn.tilt_from_gravity(self.accel))


def parse_state(data) -> MotorState:
    """Decode the 10-byte state of request 0x32."""
    raw = bytes(data)
    if len(raw) != 10:
        raise KinectError(f"Kinect motor state: expected 10 bytes, got {len(raw)} ({raw.hex()})")
    x, y, z = struct.unpack(">hhh", raw[2:8])
    t = struct.unpack("b", raw[8:9])[0]
    return MotorState((x, y, z), None if t == -128 else math.radians(t / 2.0), raw[9], raw)


def encode_state(accel_counts, tilt_half_degrees: int, status: int) -> bytes:
    """The 10 bytes the device would send (for fakes and tests)."""
    return b"\x00\x00" + struct.pack(">hhh", *(int(a) for a in accel_counts)) + struct.pack(
        "bB", int(tilt_half_degrees), int(status))


def tilt_request_value(degrees: float) -> int:
    """wValue of the set-tilt request: int16(round(2 x degrees)) as the unsigned 16-bit
    field USB carries (two's complement, as libfreenect's (int16_t) cast gives)."""
    return int(round(2.0 * degrees)) & 0xFFFF


def _usb_error_errno(exc) -> int | None:
    e = getattr(exc, "errno", None)
    if e is None:
        backend = getattr(exc, "backend_error_code", None)
        # libusb's LIBUSB_ERROR_ACCESS / NO_DEVICE
        e = {-3: errno.EACCES, -4: errno.ENODEV}.get(backend)
    return e


class KinectMotor:
    """Motor, LED and accelerometer of one Kinect v1 (model 1414).

    device: a pyusb device (anything with ``ctrl_transfer(bmRequestType, bRequest,
        wValue, wIndex, data_or_wLength, timeout)``).
    """

    def __init__(self, device, *, timeout_ms: int = 1000, dispose=None):
        self.device = device
        self.timeout_ms = timeout_ms
        self._dispose = dispose

    @classmethod
    def open(cls, *, find=None, backend=None, index: int = 0, check_ready: bool = True) -> KinectMotor:
        """The ``index``-th Kinect v1 motor on the bus. ``find`` defaults to
        ``usb.core.find`` and ``backend`` to pyusb's default (libusb-1.0)."""
        try:
            import usb.core
            import usb.util
        except ImportError:
            raise KinectError("the Kinect motor needs pyusb: pip install pyusb") from None
        find = find or usb.core.find
        try:
            devices = list(find(find_all=True, idVendor=VENDOR_ID, idProduct=MOTOR_PRODUCT_ID,
                                backend=backend) or [])
        except usb.core.NoBackendError:
            raise KinectError("no USB backend: pyusb needs libusb-1.0 "
                              "(apt-get install libusb-1.0-0)") from None
        except usb.core.USBError as exc:
            raise cls._translate(exc, "looking for the Kinect") from None
        if len(devices) <= index:
            raise KinectNotFoundError(
                f"no Kinect v1 motor found (USB {VENDOR_ID:04x}:{MOTOR_PRODUCT_ID:04x}"
                + (f", index {index} of {len(devices)}" if devices else "")
                + "): is the Kinect plugged in and powered (it needs its mains adapter)? "
                  "A Kinect for Windows / model 1473 has no separate motor device")
        motor = cls(devices[index], dispose=usb.util.dispose_resources)
        if check_ready and not motor.ready():
            raise KinectError("the Kinect motor did not report ready (0x22) to request 0x10")
        return motor

    @staticmethod
    def _translate(exc, what: str) -> KinectError:
        e = _usb_error_errno(exc)
        if e == errno.EACCES:
            return KinectPermissionError(f"permission denied {what} (USB {VENDOR_ID:04x}:"
                                         f"{MOTOR_PRODUCT_ID:04x}): {UDEV_HINT}")
        if e in (errno.ENODEV, errno.ENOENT):
            return KinectNotFoundError(f"the Kinect disappeared {what} (unplugged?): {exc}")
        if e == errno.ETIMEDOUT:
            return KinectError(f"the Kinect did not answer {what} within the timeout: {exc}")
        return KinectError(f"USB error {what}: {exc}")

    def _ctrl(self, request_type: int, request: int, value: int, index: int, data_or_length, what: str):
        try:
            return self.device.ctrl_transfer(request_type, request, value, index, data_or_length,
                                             self.timeout_ms)
        except OSError as exc:  # usb.core.USBError is an IOError
            raise self._translate(exc, what) from None

    # -- requests -----------------------------------------------------------------

    def ready(self) -> bool:
        data = bytes(self._ctrl(0xC0, 0x10, 0x0000, 0x0000, 1, "checking the motor is ready"))
        return len(data) == 1 and data[0] == READY

    def set_led(self, option: int | LED) -> None:
        opt = int(option)
        if not 0 <= opt <= 6:
            raise ValueError(f"LED option {opt}: expected 0..6 (0 off, 1 green, 2 red, 3 yellow, "
                             f"4 blink green, 6 blink red/yellow)")
        self._ctrl(0x40, 0x06, opt, 0x0000, b"", f"setting the LED to {opt}")

    def set_tilt_degrees(self, degrees: float) -> float:
        """Command the tilt in degrees (positive up). Clamped to +-27; beyond +-31 is
        a TiltRangeError. Returns the degrees sent (half-degree steps)."""
        if not math.isfinite(degrees):
            raise TiltRangeError(f"tilt {degrees!r}: not a number")
        if abs(degrees) > TILT_HARD_LIMIT_DEG:
            raise TiltRangeError(f"tilt {degrees:.1f} degrees is beyond the motor's +-31 degree range "
                                 f"(it moves within +-{TILT_LIMIT_DEG:.0f})")
        d = max(-TILT_LIMIT_DEG, min(TILT_LIMIT_DEG, float(degrees)))
        value = tilt_request_value(d)
        self._ctrl(0x40, 0x31, value, 0x0000, b"", f"setting the tilt to {d:.1f} degrees")
        return round(2.0 * d) / 2.0

    def set_tilt(self, angle: float) -> float:
        """:meth:`set_tilt_degrees` in radians; returns the radians sent."""
        return math.radians(self.set_tilt_degrees(math.degrees(angle)))

    def read_state(self) -> MotorState:
        return parse_state(self._ctrl(0xC0, 0x32, 0x0000, 0x0000, 10, "reading the motor state"))

    def wait_until_stopped(self, timeout: float = 5.0, poll: float = 0.05, clock=time.monotonic,
                           sleep=time.sleep) -> MotorState:
        """Poll until the motor stops (status 0 or 1); KinectError after ``timeout`` s."""
        start = clock()
        while True:
            state = self.read_state()
            if state.status in (MotorStatus.STOPPED, MotorStatus.LIMIT):
                return state
            if clock() - start > timeout:
                raise KinectError(f"the Kinect motor was still moving after {timeout:.1f} s "
                                  f"(status {state.status_name})")
            sleep(poll)

    def close(self) -> None:
        if self._dispose is not None:
            self._dispose(self.device)
            self._dispose = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------- live sensor


class KinectV1Sensor:
    """A live Kinect v1: motor, LED and accelerometer through :class:`KinectMotor`,
    depth and colour through libfreenect's Python binding (``import freenect``), which
    pyusb alone cannot stream. Implements the capture session's sensor protocol.

    Depth is requested registered to colour in millimetres (``DEPTH_REGISTERED``), so
    the nominal 640x480 intrinsics of :data:`capture.kinect_sim.KINECT_V1_INTRINSICS`
    apply until a calibration is given.
    """

    kind = "kinect-v1"
    has_motor = True

    def __init__(self, motor: KinectMotor | None = None, *, freenect=None,
                 intrinsics: Intrinsics | None = None, index: int = 0, clock=time.monotonic):
        if freenect is None:
            try:
                import freenect  # type: ignore[import-not-found]
            except ImportError:
                raise KinectError(
                    "Kinect v1 depth and colour need libfreenect's Python binding ('import freenect' "
                    "failed): install libfreenect with its Python wrapper (e.g. apt-get install "
                    "python3-freenect, or build libfreenect with -DBUILD_PYTHON3=ON); the motor, LED "
                    "and accelerometer work without it (capture.motor.KinectMotor)") from None
        self.freenect = freenect
        self.motor = motor or KinectMotor.open()
        from .kinect_sim import KINECT_V1_INTRINSICS

        self.intrinsics = intrinsics or KINECT_V1_INTRINSICS
        self.index = index
        self.clock = clock
        self._state: MotorState | None = None

    @property
    def name(self) -> str:
        return "Kinect v1 (model 1414)"

    def describe(self) -> dict:
        return {"kind": self.kind, "name": self.name, "intrinsics": self.intrinsics.to_json(),
                "accelerometer_axes": "Kinect SDK frame converted to OpenCV camera (DEVICE_TO_CAMERA)"}

    def begin_pose(self, label: str) -> None:
        self.motor.set_led(LED.BLINK_GREEN)

    def ground_truth(self, label: str) -> None:
        return None

    def set_tilt(self, angle: float) -> float:
        return self.motor.set_tilt(angle)

    def _read(self) -> MotorState:
        self._state = self.motor.read_state()
        return self._state

    @property
    def tilt(self) -> float | None:
        return self._read().tilt

    @property
    def accel(self) -> np.ndarray:
        return self._read().accel

    @property
    def motor_status(self) -> str:
        return self._read().status_name

    def frames(self, interval: float | None = None):
        from .session import Pacer

        fn = self.freenect
        pacer = Pacer(interval)
        while True:
            got = fn.sync_get_depth(self.index, fn.DEPTH_REGISTERED)
            video = fn.sync_get_video(self.index, fn.VIDEO_RGB)
            if got is None or video is None:
                raise KinectError("libfreenect returned no frame: is the Kinect camera (USB 045e:02ae) "
                                  "connected and not in use by another program?")
            now = self.clock()
            if not pacer.take(now):
                continue
            depth_mm, _ = got
            rgb, _ = video
            state = self._read()
            depth = np.asarray(depth_mm, dtype=np.float32) / 1000.0
            yield Frame(depth, np.ascontiguousarray(rgb, dtype=np.uint8), now, state.tilt, state.accel)

    def close(self) -> None:
        try:
            self.motor.set_led(LED.GREEN)
        except KinectError:
            pass
        sync_stop = getattr(self.freenect, "sync_stop", None)
        if sync_stop is not None:
            sync_stop()
        self.motor.close()
