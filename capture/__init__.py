"""Capture: virtual subjects, sensors (simulated Kinect v1, Kinect v1 motor over USB,
RealSense / Azure Kinect through Open3D), recorded sessions and the four-pose capture
protocol. Depends on ``avatars`` and ``motions`` only, never on ``runtime``.

Heavy libraries (moderngl, Open3D, pyusb) are imported only when a sensor is opened.
"""

from .kinect_sim import KinectSimSettings, SceneSettings, SimulatedKinect, camera_to_world
from .motor import KinectMotor, KinectNotFoundError, KinectPermissionError, KinectV1Sensor, TiltRangeError
from .noise import NoiseSettings, kinect_noise
from .open3d_sensors import AzureKinectSensor, RealSenseSensor, SensorUnavailableError
from .recording import (
    Frame,
    Intrinsics,
    Recording,
    RecordingError,
    RecordingWriter,
    read_tum_frame,
    read_tum_sequence,
)
from .session import Prompt, Sensor, SessionResult, SessionSettings, capture_session, simulated_session
from .subjects import (
    KEY_POSES,
    HumanShape,
    MeshingSettings,
    PerturbationSettings,
    Subject,
    SubjectError,
    SubjectPose,
    key_poses,
    makehuman_subject,
    mesh_subject,
    parametric_human,
    subject_from_name,
)

__all__ = [
    "KEY_POSES", "AzureKinectSensor", "Frame", "HumanShape", "Intrinsics", "KinectMotor",
    "KinectNotFoundError", "KinectPermissionError", "KinectSimSettings", "KinectV1Sensor",
    "MeshingSettings", "NoiseSettings", "PerturbationSettings", "Prompt", "RealSenseSensor", "Recording",
    "RecordingError", "RecordingWriter", "SceneSettings", "SensorUnavailableError", "Sensor",
    "SessionResult", "SessionSettings", "SimulatedKinect", "Subject", "SubjectError", "SubjectPose",
    "TiltRangeError", "camera_to_world", "capture_session", "key_poses", "kinect_noise",
    "makehuman_subject", "mesh_subject", "parametric_human", "read_tum_frame", "read_tum_sequence",
    "simulated_session", "subject_from_name",
]
