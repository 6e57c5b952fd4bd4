"""Recording backends behind the Robot/Sensor protocols of collector.record.devices.base: the simulator, a synthetic
source (benchmarks, dry runs of the recording pipeline) and the real setup's hardware (optional extra)."""
from .base import DeviceError, Frame, Robot, Sensor, StepResult, end_marker

__all__ = ["DeviceError", "Frame", "Robot", "Sensor", "StepResult", "end_marker", "open_hardware"]


def open_hardware(spec, args):
    """The real setup for a task: the xArm (with its pose) and a sensor per modality of the spec.

    rgb and depth come from one RealSense (depth aligned to colour), tactile from a GelSight Mini (UVC camera),
    audio from a microphone. Returns (robot, sensors beside it)."""
    from .xarm import XArmRobot
    if not args.xarm_ip:
        raise DeviceError("--robot xarm needs the arm's address: --xarm-ip IP (or $MSBOT_XARM_IP)")
    sensors = []
    if {"rgb", "depth"} & set(spec.modalities):
        from .realsense import RealSense
        cam = RealSense(serial=args.camera, depth="depth" in spec.modalities)
        sensors += [cam.color] + ([cam.depth] if "depth" in spec.modalities else [])
    if "tactile" in spec.modalities:
        from .gelsight import GelSight
        sensors.append(GelSight(args.tactile_device))
    if "audio" in spec.modalities:
        from .microphone import Microphone
        sensors.append(Microphone(args.mic_device))
    return XArmRobot(args.xarm_ip, control_hz=spec.control_hz), sensors
