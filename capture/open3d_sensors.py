"""Real depth cameras through Open3D's sensor classes, behind the capture session's
sensor protocol (:class:`capture.session.Sensor`), with clear errors when the wheel,
the vendor library or the device is missing.

- Intel RealSense: ``open3d.t.io.RealSenseSensor`` (librealsense is inside the PyPI
  wheel; no extra system library). Depth aligned to colour, intrinsics from the device.
- Azure Kinect: ``open3d.io.AzureKinectSensor``, which loads the Azure Kinect SDK
  (``libk4a.so``) at run time. Open3D aborts the whole process when that library is
  missing, so it is looked for first (:func:`k4a_library`) and its absence is a
  :class:`SensorUnavailableError`. The live sensor does not expose its calibration in
  Open3D's Python API: pass ``intrinsics`` (the default is a nominal 1280x720 colour
  camera, fx = fy = 605 px).

Neither camera has a tilt motor: ``has_motor`` is False, ``tilt`` and ``accel`` are None
and the session captures each key pose without sweeping.
"""

from __future__ import annotations

import ctypes
import os
import time

import numpy as np

from .recording import Frame, Intrinsics

#: Nominal Azure Kinect colour camera at 720p (depth aligned to it).
AZURE_720P_INTRINSICS = Intrinsics(1280, 720, 605.0, 605.0, 639.5, 359.5)


class SensorUnavailableError(OSError):
    """The sensor's software or hardware is not available on this machine."""


def _open3d(o3d=None):
    if o3d is not None:
        return o3d
    try:
        import open3d
    except ImportError as exc:
        raise SensorUnavailableError(f"Open3D is not importable ({exc}): pip install open3d-cpu") from None
    return open3d


def k4a_library(names=("libk4a.so",), env=None) -> str | None:
    """The Azure Kinect SDK library that Open3D would load (searched as Open3D does: the
    loader's path, then each LD_LIBRARY_PATH folder), or None."""
    env = os.environ if env is None else env
    dirs = [""] + [d for d in env.get("LD_LIBRARY_PATH", "").split(":") if d]
    for name in names:
        for d in dirs:
            path = os.path.join(d, name) if d else name
            try:
                ctypes.CDLL(path)
            except OSError:
                continue
            return path
    return None


class _NoMotor:
    has_motor = False

    @property
    def tilt(self):
        return None

    @property
    def accel(self):
        return None

    @property
    def motor_status(self) -> str:
        return "none"

    def set_tilt(self, angle: float) -> float:
        raise SensorUnavailableError(f"{self.name} has no tilt motor")

    def begin_pose(self, label: str) -> None:
        pass

    def ground_truth(self, label: str) -> None:
        return None


class RealSenseSensor(_NoMotor):
    """An Intel RealSense camera (D4xx / L515) through ``open3d.t.io.RealSenseSensor``.

    width, height, fps: requested depth and colour stream format.
    serial: a camera's serial number ('' = the first one).
    """

    kind = "realsense"

    def __init__(self, *, width: int = 640, height: int = 480, fps: int = 30, serial: str = "",
                 o3d=None, clock=time.monotonic):
        o3d = _open3d(o3d)
        cls = getattr(getattr(o3d, "t", None) and o3d.t.io, "RealSenseSensor", None)
        if cls is None:
            raise SensorUnavailableError("this Open3D build has no RealSense support "
                                         "(open3d.t.io.RealSenseSensor is missing); install the PyPI "
                                         "wheel (pip install open3d-cpu or open3d)")
        if not cls.list_devices():
            raise SensorUnavailableError("no RealSense camera found: is it plugged into a USB 3 port? "
                                         "(Open3D's librealsense sees no device; on Linux the udev rules "
                                         "99-realsense-libusb.rules may be missing)")
        config = o3d.t.io.RealSenseSensorConfig({
            "serial": serial, "color_format": "RS2_FORMAT_RGB8", "color_resolution": f"{width},{height}",
            "depth_format": "RS2_FORMAT_Z16", "depth_resolution": f"{width},{height}", "fps": str(fps)})
        self.o3d = o3d
        self.clock = clock
        self.sensor = cls()
        try:
            self.sensor.init_sensor(config, 0, "")
            self.sensor.start_capture(False)
        except RuntimeError as exc:
            raise SensorUnavailableError(f"the RealSense camera would not start {width}x{height} at "
                                         f"{fps} fps: {exc}") from None
        meta = self.sensor.get_metadata()
        k = meta.intrinsics
        fx, fy = k.get_focal_length()
        cx, cy = k.get_principal_point()
        self.intrinsics = Intrinsics(int(k.width), int(k.height), float(fx), float(fy), float(cx), float(cy))
        self.depth_scale = float(meta.depth_scale) or 1000.0
        self.serial = str(getattr(meta, "serial_number", serial))

    @property
    def name(self) -> str:
        return f"Intel RealSense {self.serial}".strip()

    def describe(self) -> dict:
        return {"kind": self.kind, "name": self.name, "intrinsics": self.intrinsics.to_json(),
                "depth_scale": self.depth_scale}

    def frames(self, interval: float | None = None):
        from .session import Pacer

        pacer = Pacer(interval)
        while True:
            rgbd = self.sensor.capture_frame(True, True)
            now = self.clock()
            if not pacer.take(now):
                continue
            yield _frame_from_rgbd(rgbd, self.depth_scale, now, self.name)

    def close(self) -> None:
        if self.sensor is not None:
            self.sensor.stop_capture()
            self.sensor = None


class AzureKinectSensor(_NoMotor):
    """An Azure Kinect through ``open3d.io.AzureKinectSensor`` (needs the Azure Kinect
    SDK, libk4a 1.4, on the system), depth aligned to colour."""

    kind = "azure-kinect"

    def __init__(self, *, index: int = 0, intrinsics: Intrinsics | None = None, config: dict | None = None,
                 o3d=None, find_library=k4a_library, clock=time.monotonic, timeout: float = 5.0):
        o3d = _open3d(o3d)
        cls = getattr(getattr(o3d, "io", None), "AzureKinectSensor", None)
        if cls is None:
            raise SensorUnavailableError("this Open3D build has no Azure Kinect support "
                                         "(open3d.io.AzureKinectSensor is missing)")
        if find_library() is None:
            raise SensorUnavailableError(
                "the Azure Kinect needs the Azure Kinect Sensor SDK: libk4a.so was not found (install "
                "libk4a1.4 and libk4a1.4-dev from packages.microsoft.com, or put the folder holding "
                "libk4a.so and libdepthengine.so on LD_LIBRARY_PATH)")
        cfg = o3d.io.AzureKinectSensorConfig(config) if config else o3d.io.AzureKinectSensorConfig()
        self.sensor = cls(cfg)
        if not self.sensor.connect(index):
            raise SensorUnavailableError(f"no Azure Kinect found at index {index}: is it plugged in and "
                                         f"powered, and does k4aviewer see it?")
        self.o3d = o3d
        self.clock = clock
        self.timeout = timeout
        self.intrinsics = intrinsics or AZURE_720P_INTRINSICS

    @property
    def name(self) -> str:
        return "Azure Kinect"

    def describe(self) -> dict:
        return {"kind": self.kind, "name": self.name, "intrinsics": self.intrinsics.to_json()}

    def frames(self, interval: float | None = None):
        from .session import Pacer

        pacer = Pacer(interval)
        waited = self.clock()
        while True:
            rgbd = self.sensor.capture_frame(True)
            now = self.clock()
            if rgbd is None:
                if now - waited > self.timeout:
                    raise SensorUnavailableError(f"the Azure Kinect delivered no frame for "
                                                 f"{self.timeout:.0f} s")
                continue
            waited = now
            if not pacer.take(now):
                continue
            frame = _frame_from_rgbd(rgbd, 1000.0, now, self.name)
            h, w = frame.depth.shape
            if (w, h) != (self.intrinsics.width, self.intrinsics.height):
                raise SensorUnavailableError(f"the Azure Kinect delivers {w}x{h} frames but its intrinsics "
                                             f"are for {self.intrinsics.width}x{self.intrinsics.height}; "
                                             f"pass matching intrinsics")
            yield frame

    def close(self) -> None:
        if self.sensor is not None:
            self.sensor.disconnect()
            self.sensor = None


def _frame_from_rgbd(rgbd, depth_scale: float, timestamp: float, name: str) -> Frame:
    """A Frame from an Open3D RGBDImage (legacy or tensor): uint16 depth in
    1/depth_scale metres, uint8 RGB colour."""
    depth, color = rgbd.depth, rgbd.color
    if hasattr(depth, "as_tensor"):  # tensor Image
        depth = depth.as_tensor().numpy()
        color = color.as_tensor().numpy()
    d = np.asarray(depth)
    c = np.asarray(color)
    if d.ndim == 3:
        d = d[..., 0]
    if d.dtype == np.uint16:
        d = d.astype(np.float32) / depth_scale
    else:
        d = d.astype(np.float32)
    if c.dtype != np.uint8:
        c = np.clip(c * (255.0 if c.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if c.ndim == 2:
        c = np.repeat(c[..., None], 3, axis=2)
    if c.shape[:2] != d.shape:
        raise SensorUnavailableError(f"{name}: colour {c.shape[1]}x{c.shape[0]} is not aligned to depth "
                                     f"{d.shape[1]}x{d.shape[0]}")
    return Frame(np.ascontiguousarray(d), np.ascontiguousarray(c[..., :3]), timestamp)
