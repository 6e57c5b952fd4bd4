"""Recording backends behind the Robot/Sensor protocols of collector.record.devices.base: the simulator, a synthetic
source (benchmarks, dry runs of the recording pipeline) and the real setup's hardware (optional extra)."""
from .base import DeviceError, Frame, Robot, Sensor, StepResult, end_marker

__all__ = ["DeviceError", "Frame", "Robot", "Sensor", "StepResult", "end_marker", "open_hardware", "sensor_choice"]


def open_hardware(spec, args):
    """The real setup for a task: the xArm (with its pose) and a sensor per modality of the spec.

    rgb and depth come from one RealSense (depth aligned to colour), tactile from a GelSight Mini (UVC camera),
    audio from a microphone. `args.sensors` (--sensors) may name fewer (none: the arm alone, e.g. against the
    fake controller). Returns (robot, sensors beside it)."""
    from .xarm import XArmRobot
    if not args.xarm_ip:
        raise DeviceError("--robot xarm needs the arm's address: --xarm-ip IP (or $MSBOT_XARM_IP)")
    wanted = sensor_choice(spec, getattr(args, "sensors", None))
    sensors = []
    if {"rgb", "depth"} & wanted:
        from .realsense import RealSense
        cam = RealSense(serial=args.camera, depth="depth" in wanted, color="rgb" in wanted)
        sensors += cam.streams()
    if "tactile" in wanted:
        from .gelsight import GelSight
        sensors.append(GelSight(args.tactile_device))
    if "audio" in wanted:
        from .microphone import Microphone
        sensors.append(Microphone(args.mic_device))
    return XArmRobot(args.xarm_ip, control_hz=spec.control_hz), sensors


def sensor_choice(spec, text: str | None) -> set[str]:
    """--sensors: a comma list of the spec's modalities, or none; default all of them."""
    if text is None:
        return set(spec.modalities)
    names = {n.strip() for n in text.split(",") if n.strip()} - {"none"}
    unknown = names - set(spec.modalities)
    if unknown:
        raise DeviceError(f"--sensors: {', '.join(sorted(unknown))} is not a modality of {spec.name} "
                          f"({', '.join(spec.modalities)}, or none)")
    return names
