"""The xArm backend through xArm-Python-SDK's own code, talking TCP to the fake controller on loopback: moves, pose,
the controller's error and warning codes, a refused command, a dropped connection, a slow controller."""
import re
import time

import numpy as np
import pytest

from collector.format.dataset import Dataset
from collector.format.episode import open_episode
from collector.format.spec import load_task
from collector.record.clock import Clock
from collector.record.devices.base import DeviceError
from collector.record.devices.probe import check_streams
from collector.record.devices.xarm import XArmRobot
from collector.record.devices.xarm_fake import MOVE_RELATIVE, PointArm, SimArm
from collector.record.recorder import RecorderConfig, Session

SPEC = load_task("pouring")
RIGHT = next(a for a in SPEC.actions if a.key == "right")
DX_MM = RIGHT.move()[0] * 1000


def open_session(ds, fake):
    robot = XArmRobot(fake.host, control_hz=SPEC.control_hz)
    return Session(ds, SPEC, SPEC.resolve_params({}), robot, "test", "keyboard", config=RecorderConfig(end_wait_s=0.5))


def drive(take, steps):
    for _ in range(steps):
        take.step(RIGHT)
        time.sleep(0.2)


def only_episode(ds):
    (row,) = ds.catalog.episodes()
    return row, open_episode(ds.path_of(row))


def test_moves_reach_the_controller_and_the_pose_comes_back(fake_xarm, tmp_path):
    fake = fake_xarm(arm=PointArm())
    with Dataset(tmp_path / "ds", create=True) as ds:
        with open_session(ds, fake) as s:
            take = s.begin()
            drive(take, 4)
            take.save()
        row, ep = only_episode(ds)
        poses = np.array([p.value for p in ep.read("pose")])
    assert row.recording_status == "complete" and row.n_steps == 4
    assert sum(r == MOVE_RELATIVE for r, _ in fake.commands) == 4          # one relative move per step
    assert fake.arm.pose()[0] == pytest.approx(200 + 4 * DX_MM, abs=1e-3)
    assert len(poses) >= 4 and ep.recording["dropped"]["pose"] == 0
    assert poses[0, 0] == pytest.approx(0.2, abs=DX_MM / 1000 + 1e-6)        # mm from the controller -> m
    assert poses[-1, 0] == pytest.approx(0.2 + 4 * DX_MM / 1000, abs=1e-5)   # the pose read back after the moves


def test_the_simulator_gripper_moves_through_the_sdk(fake_xarm):
    arm = SimArm("pouring")
    x0 = arm.pose()[0]
    robot = XArmRobot(fake_xarm(arm=arm).host)
    robot.connect(Clock())
    try:
        for _ in range(3):
            robot.step(RIGHT.move())
            time.sleep(0.25)
        x_mm = robot.position()[0] * 1000
    finally:
        robot.disconnect()
    assert x_mm - x0 > 1.5 * DX_MM, (x0, x_mm)     # three steps right moved the scene's gripper


def test_emergency_stop_at_connect_is_one_line_naming_the_code(fake_xarm):
    fake = fake_xarm()
    fake.raise_error(1, sticky=True)                # an E-stop: clean_error cannot clear it
    with pytest.raises(DeviceError, match=r"error 1 \(The Emergency Stop Button .*\) does not clear"):
        XArmRobot(fake.host).connect(Clock())


def test_no_controller_at_the_address():
    pytest.importorskip("xarm")
    t = time.monotonic()
    with pytest.raises(DeviceError, match="xArm 127.0.0.254: no controller answers"):
        XArmRobot("127.0.0.254").connect(Clock())
    assert time.monotonic() - t < 10


@pytest.mark.parametrize("fault, message", [
    (lambda f: f.raise_error(22), r"controller error 22 \(Self-Collision Error\)"),
    (lambda f: f.refuse(MOVE_RELATIVE), r"set_position failed with code 10 \(the controller refused the command\)"),
    (lambda f: f.drop(), r"connection lost"),
], ids=["controller-error", "refused-move", "dropped-connection"])
def test_a_fault_mid_episode_saves_the_take_as_interrupted(fake_xarm, tmp_path, fault, message):
    fake = fake_xarm()
    with Dataset(tmp_path / "ds", create=True) as ds:
        with open_session(ds, fake) as s:
            take = s.begin()
            drive(take, 3)
            fault(fake)
            time.sleep(0.5)                         # a report period or two: the SDK learns the error code
            with pytest.raises(DeviceError) as e:
                drive(take, 3)
        row, ep = only_episode(ds)
        logs = [m.value for m in ep.read("log")]
    assert re.search(message, str(e.value)), str(e.value)
    assert str(e.value).startswith(f"xArm {fake.host}: ") and "\n" not in str(e.value)
    assert f"saved as {row.id}" in str(e.value)
    assert row.recording_status.startswith("interrupted") and row.n_steps == 3
    assert any(re.search(message, text) for text in logs), logs                      # the reason is in /log too
    assert ep.recording["reason"] == str(e.value).split("; the take")[0]


def test_a_warning_is_logged_and_recording_goes_on(fake_xarm, tmp_path):
    fake = fake_xarm()
    notices = []
    with Dataset(tmp_path / "ds", create=True) as ds:
        robot = XArmRobot(fake.host)
        with Session(ds, SPEC, SPEC.resolve_params({}), robot, "test", "keyboard", on_notice=notices.append,
                     config=RecorderConfig(end_wait_s=0.5)) as s:
            take = s.begin()
            drive(take, 2)
            fake.raise_warning(11)
            time.sleep(0.5)
            drive(take, 3)
            take.save()
        row, ep = only_episode(ds)
        logs = [m.value for m in ep.read("log")]
    warning = f"xArm {fake.host}: controller warning 11 (Current controller cache is full)"
    assert row.recording_status == "complete" and row.n_steps == 5
    assert logs.count(warning) == 1 and notices.count(warning) == 1     # said once, not every step
    assert sum(r == MOVE_RELATIVE for r, _ in fake.commands) == 5       # a warning refuses nothing


def test_a_slow_controller_shows_as_a_lower_pose_rate_with_drops(fake_xarm):
    """Every reply 300 ms late at a 200 ms poll period: the figures must say so, not burst to look right."""
    fake = fake_xarm()
    robot = XArmRobot(fake.host)
    clock = Clock()
    robot.connect(clock)
    fake.latency_s = 0.3                                           # slow from here on (connecting is not the test)
    try:
        (pose,) = check_streams(robot.sensors(), clock, 2.5)
        rtt = sorted(robot.sensors()[0].round_trips_ms)
    finally:
        robot.disconnect()
    gaps = np.diff(pose.stamps) / 1e9
    assert pose.error is None and 4 <= pose.frames <= 9
    assert 2.0 < pose.rate_hz < 4.2 and pose.dropped >= 2         # about 3.3 Hz; the missed ticks counted
    assert gaps.min() > 0.25                                       # no catch-up burst after a late poll
    assert rtt[len(rtt) // 2] > 250                                # the round trip as measured


def test_check_against_a_healthy_controller(fake_xarm):
    robot = XArmRobot(fake_xarm().host)
    clock = Clock()
    robot.connect(clock)
    try:
        (pose,) = check_streams(robot.sensors(), clock, 1.5)
        info = robot.info()
    finally:
        robot.disconnect()
    assert pose.ok and pose.dropped == 0 and 4.0 < pose.rate_hz < 6.0
    assert info["version"].endswith("v2.5.5") and info["error"] == 0 and info["state"] in (1, 2)
