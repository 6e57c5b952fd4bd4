"""msbot collect --robot xarm, msbot check and msbot devices against the fake controller, as a lab runs them."""
import json
import subprocess
import sys

from record_testkit import RIGHT, Terminal

from collector.format.dataset import Dataset
from collector.record.devices.xarm_fake import MOVE_RELATIVE

MSBOT = [sys.executable, "-m", "collector.cli"]


def msbot(*args, timeout=60):
    return subprocess.run([*MSBOT, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def test_keyboard_take_through_the_sdk_and_a_dropped_connection(fake_xarm, tmp_path):
    fake = fake_xarm()
    root = tmp_path / "ds"
    term = Terminal(root, "--robot", "xarm", "--xarm-ip", fake.host, "--teleop", "keyboard", "--sensors", "none",
                    "--display", "none", "--episodes", "2")
    try:
        term.start_take()
        term.hold(RIGHT, 1.2)
        term.send(b"\r", then=0.1)                   # save episode 1
        term.wait_for(b"saved episode 1")
        term.out = b""
        term.start_take()
        term.hold(RIGHT, 0.8)
        fake.drop()                                   # the cable is pulled mid-take
        term.hold(RIGHT, 0.6)
        assert term.wait(30) == 2
    finally:
        term.kill()
    out = term.out.decode(errors="replace")
    errors = [line for line in out.splitlines() if "msbot: error:" in line]
    assert len(errors) == 1 and f"xArm {fake.host}: connection lost" in errors[0], out[-1500:]
    assert "saved as" in errors[0] and "Traceback" not in out
    with Dataset(root) as ds:
        rows = sorted(ds.catalog.episodes(), key=lambda r: r.id)
    assert [r.recording_status.split("-")[0] for r in rows] == ["complete", "interrupted"]
    assert rows[0].n_steps >= 4 and rows[1].n_steps >= 2
    assert sum(r == MOVE_RELATIVE for r, _ in fake.commands) >= 6


def test_msbot_check_and_devices_json(fake_xarm):
    fake = fake_xarm()
    r = msbot("check", "--xarm-ip", fake.host, "--sensors", "none", "--seconds", "1.5", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    (pose,) = report["streams"]
    assert pose["stream"] == "pose" and pose["error"] is None and pose["dropped"] == 0
    assert 4.0 < pose["rate_hz"] < 6.0 and report["round_trip_ms"]["median"] < 100
    r = msbot("devices", "--xarm-ip", fake.host, "--json")
    assert r.returncode == 0, r.stderr
    arm = json.loads(r.stdout)["xarm"]
    assert arm["reachable"] and arm["sn"] == "XF1304FAKE01" and arm["error"] == ""


def test_device_faults_from_the_cli_are_one_line_exit_2(fake_xarm, tmp_path):
    fake = fake_xarm()
    fake.raise_error(2, sticky=True)
    for args, name in [(["check", "--xarm-ip", fake.host, "--sensors", "none"], "error 2 (The Emergency IO"),
                       (["check", "--xarm-ip", "127.0.0.254", "--sensors", "none"], "xArm 127.0.0.254"),
                       (["check", "--xarm-ip", fake.host, "--sensors", "sonar"], "--sensors: sonar"),
                       (["check", "--sensors", "none"], "--xarm-ip"),
                       (["collect", tmp_path / "d", "--robot", "xarm", "--teleop", "scripted"], "--teleop keyboard")]:
        r = msbot(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr and name in r.stderr, (args, r.stderr)
