"""Every table the CLI prints fits the terminal: at 80 and 60 columns nothing is cut to "…", whole episode ids and the
key values are there, the columns left out are named under the table, and --json is the same at any width. The
commands run as a user runs them (a subprocess with COLUMNS set, and one in a real pseudo-terminal of 80 columns);
the device tables, which need hardware, are printed in process from realistic reports."""
import json
import os
import pty
import re
import struct
import subprocess
import sys
import termios
from concurrent.futures import ThreadPoolExecutor
from fcntl import ioctl

import pytest
from rich.cells import cell_len

from collector import Dataset, load_task
from collector.cli import main
from collector.record.synthetic import make_episode, pick_and_place
from collector.tables import PIPED_WIDTH

MSBOT = [sys.executable, "-m", "collector.cli"]
POUR = ["pouring-20261224-183512-007", "pouring-20261224-190204-012"]
ARM = "so101_pick-episode_000012"
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two pouring takes with long ids and parameters, an imported-looking joint-space episode, labelled by rules,
    the truth and two annotators, and assigned."""
    root = tmp_path_factory.mktemp("wide") / "ds"
    pouring, arm = load_task("pouring"), load_task("tests/data/specs/so101_pick.toml")
    ids = [a.id for a in pouring.actions]
    with Dataset(root, create=True) as ds:
        for j, eid in enumerate(POUR):
            n = 40 + 8 * j
            make_episode(ds, pouring, [ids[(k // 3 + j) % len(ids)] for k in range(n)],
                         truth=[min(3, 4 * k // n) for k in range(n)], episode_id=eid, seed=j, size=(16, 12),
                         params={"initial_mass_g": 120, "target_mass_g": 40}, rates={"rgb": 2.0, "tactile": 2.0})
        actions, states, truth = pick_and_place(12, arm.control_hz)
        make_episode(ds, arm, actions, truth=truth, states=states, episode_id=ARM, size=(16, 12),
                     rates={"front": 1.0, "wrist": 1.0})
        for row in ds.catalog.episodes():
            t = ds.catalog.newest(row.id, "truth").labels
            ds.catalog.add_revision(row.id, t, "human", "anastasia.kowalczyk")
            ds.catalog.add_revision(row.id, [min(max(t), x + (k % 9 == 0)) for k, x in enumerate(t)], "human",
                                    "benedikt")
    for argv in (["label", "rules", root], ["assign", root, "--annotators", "anastasia.kowalczyk,benedikt",
                                            "--overlap", "0.5"]):
        assert main([str(a) for a in argv]) == 0
    return root


def run(*argv, columns=80):
    env = {**os.environ, "COLUMNS": str(columns)}
    r = subprocess.run([*MSBOT, *map(str, argv)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout


def assert_fits(out: str, width: int, *present: str):
    assert "…" not in out, out
    wide = [line for line in out.splitlines() if cell_len(line) > width]
    assert not wide, "\n".join(wide)
    for text in present:
        assert text in out, (text, out)


def eval_json(ds, source="rule", against="truth"):
    rc_out = subprocess.run([*MSBOT, "label", "eval", str(ds), "--source", source, "--against", against, "--json"],
                            capture_output=True, text=True, timeout=120)
    return json.loads(rc_out.stdout)


def test_info_eval_and_agreement_fit_the_terminal(dataset):
    commands = [(argv, columns) for columns in (80, 60) for argv in (
        ("info", dataset), ("label", "eval", dataset, "--source", "rule", "--against", "truth"),
        ("label", "agreement", dataset))]
    with ThreadPoolExecutor(2) as pool:   # independent processes, two at a time
        outs = pool.map(lambda c: run(*c[0], columns=c[1]), commands)
        r = eval_json(dataset)
    outs = dict(zip(((argv[0] if argv[0] == "info" else argv[1], columns) for argv, columns in commands), outs))
    values = [f"{100 * row['accuracy']:.2f}" for row in r["rows"]] + [f"{row['f1']['25']:.1f}" for row in r["rows"]]
    for columns in (80, 60):
        assert_fits(outs["info", columns], columns, *POUR, ARM, "score", "issues", f"left out at {columns} columns")
        assert_fits(outs["eval", columns], columns, *POUR, ARM, "acc %", "F1@25", *values)
        assert_fits(outs["agreement", columns], columns, "acc %", "F1@25", "human:benedikt", "truth",
                    *(["human:anastasia.kowalczyk"] if columns == 80 else []))   # at 60 the longest names fold


def test_one_episode_and_the_queues_fit_80_columns(dataset):
    out = run("info", dataset / "episodes" / f"{POUR[0]}.mcap")
    assert_fits(out, 80, POUR[0], "stream", "rate (Hz)", "tactile")
    out = run("assign", dataset)
    assert_fits(out, 80, "anastasia.kowalczyk", "benedikt", "assigned")


def test_a_real_terminal_of_80_columns_and_a_pipe(dataset):
    """In a pseudo-terminal 80 wide (no COLUMNS), as a terminal runs it; piped with no COLUMNS, every column."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    leader, follower = pty.openpty()
    ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 80, 0, 0))
    proc = subprocess.Popen([*MSBOT, "label", "eval", str(dataset), "--source", "rule", "--against", "human"],
                            stdin=follower, stdout=follower, stderr=follower, env=env)
    os.close(follower)
    chunks = []
    while True:
        try:
            data = os.read(leader, 65536)
        except OSError:   # EIO: the terminal's other end closed
            break
        if not data:
            break
        chunks.append(data)
    os.close(leader)
    assert proc.wait(60) == 0
    out = ANSI.sub("", b"".join(chunks).decode()).replace("\r", "")
    r = eval_json(dataset, against="human")
    assert_fits(out, 80, *POUR, ARM, "F1@25", *(f"{100 * row['accuracy']:.2f}" for row in r["rows"]))
    piped = subprocess.run([*MSBOT, "label", "eval", str(dataset), "--source", "rule", "--against", "human"],
                           capture_output=True, text=True, env=env, timeout=120).stdout
    assert_fits(piped, PIPED_WIDTH, *POUR, "F1@10", "F1@50", "bnd err")
    assert "left out" not in piped


def test_json_is_the_same_at_any_width(dataset, monkeypatch, capsys):
    outs = []
    for columns in ("60", "200"):
        monkeypatch.setenv("COLUMNS", columns)
        for argv in (["label", "eval", dataset, "--source", "rule", "--against", "truth", "--json"],
                     ["label", "agreement", dataset, "--json"]):
            assert main([str(a) for a in argv]) == 0
            outs.append(json.loads(capsys.readouterr().out))
    assert outs[:2] == outs[2:]


REPORT = {"robot": "xarm", "arm": {"ip": "192.168.1.207", "version": "v2.4.101", "error": 0, "warning": 0},
          "streams": [{"stream": "rgb", "device": "RealSense D435 123622270071 (USB 3.2)", "frames": 89,
                       "rate_hz": 29.7, "expected_hz": 30.0, "unit": "frames", "dropped": 0, "longest_gap_s": 0.041,
                       "error": None},
                      {"stream": "audio", "device": "USB PnP Sound Device: Audio (hw:2,0)", "frames": 132300,
                       "rate_hz": 44100.0, "expected_hz": 44100.0, "unit": "samples", "dropped": 0,
                       "longest_gap_s": 0.012, "error": None},
                      {"stream": "tactile", "device": "/dev/video4 GelSight Mini R0B 28J8-CGJQ", "frames": 12,
                       "rate_hz": 4.0, "expected_hz": 15.0, "unit": "frames", "dropped": 33, "longest_gap_s": 1.52,
                       "error": "the camera stopped delivering frames after 0.8 s (USB bandwidth?)"}]}
FOUND = {"cameras": [{"kind": "realsense", "name": "Intel RealSense D435", "serial": "123622270071",
                      "modes": [f"color {w}x{h}@{f} rgb8" for w, h in ((640, 480), (1280, 720)) for f in (15, 30)]},
                     {"kind": "uvc", "name": "GelSight Mini R0B 28J8-CGJQ: GelSight Mini", "device": "/dev/video4",
                      "modes": ["320x240@25 MJPG"]}],
         "audio": [{"index": 7, "name": "USB PnP Sound Device: Audio (hw:2,0)", "channels": 1,
                    "default_rate": 44100.0}], "xarm": None, "notes": []}


@pytest.mark.parametrize("columns", [80, 60])
def test_device_tables_fit(columns, monkeypatch, capsys):
    from collector.cli.devices import _print_check
    from collector.tables import console
    monkeypatch.setenv("COLUMNS", str(columns))
    _print_check(console(), REPORT)
    monkeypatch.setattr("collector.record.devices.probe.find_devices", lambda ip: FOUND)
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert_fits(out, columns, "rgb", "audio", "tactile", "29.7/30", "stopped", "123622270071",
                "GelSight", "44100")
