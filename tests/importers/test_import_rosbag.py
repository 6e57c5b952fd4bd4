"""msbot import rosbag: bags written with rosbags' own writers (ROS 1, ROS 2 sqlite3, ROS 2 MCAP) holding every type
the importer converts, imported and compared with what went in; the starting map and spec; splitting; times;
resuming; bad input; the chain (info, changepoint, export mcap); and the public bags of tests/data."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from bag_testkit import (AUDIO_CHUNK, AUDIO_RATE, HEADER_LAG_NS, JOINT_NAMES, STORAGES, T0, Msgs, rgb_frame, scene,
                      write_bag)

from collector.errors import UserError
from collector.format.dataset import Dataset
from collector.format.episode import Episode
from collector.format.spec import parse_task
from collector.interchange.importing import STAGING
from collector.interchange.rosbag_import import RosbagImportConfig, import_rosbag, print_map, print_spec
from collector.interchange.rosbag_map import parse_map
from collector.interchange.rosbag_msgs import Bag, image_array, metres_to_mm

DATA = Path(__file__).parent.parent / "data"

FULL_MAP = """
[steps]
topic = "/arm/joint_command"

[streams.rgb]
topic = "/camera/color/image_raw"
[streams.bgr]
topic = "/camera/bgr"
encoding = "png"
[streams.depth]
topic = "/camera/depth/image_raw"
encoding = "delta:step_mm=1"
[streams.depth32]
topic = "/camera/depth32"
encoding = "delta:step_mm=1"
[streams.jpeg]
topic = "/camera/color/image_raw/compressed"
[streams.cdepth]
topic = "/camera/depth/image_raw/compressedDepth"
encoding = "raw"
[streams.cdepth32]
topic = "/camera/depth32/compressedDepth"
[streams.state]
topic = "/joint_states"
[streams.velocity]
topic = "/joint_states"
field = "velocity"
[streams.wrench]
topic = "/ft_sensor"
[streams.pose]
tf = ["world", "tool0"]
[streams.ee]
topic = "/ee_pose"
[streams.audio]
topic = "/audio/audio"
info = "/audio/audio_info"
[streams.mic]
topic = "/mic/audio_stamped"
info = "/mic/audio_info"
"""


def only_episode(ds: Path) -> Path:
    files = sorted((ds / "episodes").glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def catalog_ids(ds: Path) -> list[str]:
    with Dataset(ds) as d:
        return sorted(r.id for r in d.catalog.episodes())


@pytest.fixture(scope="module", params=STORAGES)
def full(request, tmp_path_factory):
    """A take with every converted type in one storage, imported with FULL_MAP."""
    root = tmp_path_factory.mktemp(f"full_{request.param}")
    topics, truth = scene(request.param)
    bag = write_bag(root / "take", request.param, topics)
    (root / "map.toml").write_text(FULL_MAP)
    report = import_rosbag([bag], root / "ds", RosbagImportConfig(map=str(root / "map.toml")))
    return bag, truth, root / "ds", report


def test_every_type_converted(full):
    bag, truth, ds, report = full
    assert report.episodes == 1 and not report.notes
    with Episode(only_episode(ds)) as ep:
        kinds = {n: s.kind for n, s in ep.streams.items()}
        assert kinds == {"action": "json", "state": "vector", "velocity": "vector", "wrench": "vector",
                         "ee": "vector", "pose": "pose", "rgb": "image", "bgr": "image", "jpeg": "image",
                         "depth": "depth", "depth32": "depth", "cdepth": "depth", "cdepth32": "depth",
                         "audio": "audio", "mic": "audio"}
        assert ep.encoding("rgb").startswith("h264") and ep.encoding("bgr") == "png"
        assert ep.encoding("jpeg") == "jpeg" and ep.encoding("cdepth32").startswith("delta:step_mm=5")
        sensors = ep.meta["sensors"]
        # colour: h264 close to the frames, png exact (the bgr8 rows' padding dropped), jpeg bytes kept as they were
        rgb = [s.value for s in ep.read("rgb")]
        assert len(rgb) == 10 and all(np.abs(a.astype(int) - b).mean() < 12 for a, b in zip(rgb, truth.rgb))
        assert all(np.array_equal(s.value, t) for s, t in zip(ep.read("bgr"), truth.rgb))
        assert [bytes(s.message.data) for s in ep.read("jpeg")] == truth.jpeg
        # depth in mm: 16UC1 exact, 32FC1 metres to mm, compressedDepth (PNG; quantised inverse depth for 32FC1)
        for stream, tol in (("depth", 0), ("depth32", 0), ("cdepth", 0), ("cdepth32", 2 + 2)):
            got = [s.value for s in ep.read(stream)]
            assert len(got) == 10
            assert all(np.abs(g.astype(int) - t).max() <= tol for g, t in zip(got, truth.depth)), stream
            assert all(g[0, 0] == 0 for g in got)   # no reading stays no reading
        # vectors at their header stamps, with their names
        t, v = ep.vectors("state")
        assert np.allclose(v, truth.joints) and t.tolist() == truth.joint_t
        assert ep.names("state") == list(JOINT_NAMES) and sensors["state"]["time"] == "header"
        assert np.allclose(ep.vectors("velocity")[1][:, 0], 0.1 * np.arange(20))
        assert ep.names("wrench")[:3] == ["force_x", "force_y", "force_z"]
        assert np.allclose(ep.vectors("wrench")[1][5], [5, 0, -1, 0, 0.5, 0])
        assert ep.names("ee") == ["x", "y", "z", "qx", "qy", "qz", "qw"]
        # the TF pair world -> tool0 through base_link (static, 0.5 m up) and link1 (turning by yaw): a full pose
        poses = ep.read("pose")
        assert len(poses) == 20
        for s, yaw in zip(poses, truth.yaw):
            p, q = s.message.pose.position, s.message.pose.orientation
            assert np.allclose([p.x, p.y, p.z], [0.1 + 0.2 * math.cos(yaw), 0.2 * math.sin(yaw), 0.5], atol=1e-9)
            assert np.allclose([q.x, q.y, q.z, q.w], [0, 0, math.sin(yaw / 2), math.cos(yaw / 2)], atol=1e-9) or \
                np.allclose([q.x, q.y, q.z, q.w], [0, 0, -math.sin(yaw / 2), -math.cos(yaw / 2)], atol=1e-9)
        assert [s.t_ns for s in poses] == truth.joint_t and s.message.frame_id == "world"
        # audio: AudioData has no header (receive time, less the chunk's length); the stamped stereo one is mixed
        audio = ep.read("audio")
        assert np.array_equal(np.concatenate([s.value for s in audio]), np.concatenate(truth.pcm))
        assert [s.t_ns for s in audio] == [t - AUDIO_CHUNK * 10**9 // AUDIO_RATE for t in truth.audio_t]
        assert audio[0].message.sample_rate == AUDIO_RATE and sensors["audio"]["time"] == "receive"
        mic = ep.read("mic")
        assert np.array_equal(np.concatenate([s.value for s in mic]), np.concatenate(truth.pcm))
        assert [s.t_ns for s in mic] == [t - HEADER_LAG_NS for t in truth.audio_t]
        # the steps: each command message, at its receive time (its header stamp is zero)
        steps = [s.message for s in ep.read("action")]
        assert [m["step"] for m in steps] == list(range(10))
        assert np.allclose(ep.action_values(), truth.commands)
        assert [s.t_ns for s in ep.read("action")] == truth.command_t
        assert sensors["action"]["time"] == "receive"
        spec = ep.spec
        assert spec.action_vector.names == JOINT_NAMES and spec.state.units == ("rad",) * 3
        assert spec.stages == ("stage_1", "stage_2", "stage_3") and spec.control_hz == 10.0
        assert spec.kind("cdepth") == "depth" and spec.sensors["wrench"].vector.units[3] == "Nm"


def test_starting_map_imports_a_typical_bag(tmp_path, msbot, capsys):
    """No map: the bag's own topics; its raw cameras mapped (their image_transport copies listed), the command
    topic gives the steps, /joint_states the state; the starting spec goes with it."""
    topics, truth = scene("mcap")
    bag = write_bag(tmp_path / "take", "mcap", topics)
    assert msbot("import", "rosbag", bag, "--print-map") == 0
    text = capsys.readouterr().out
    m = parse_map(text)
    assert m.steps.topic == "/arm/joint_command" and m.streams["state"].topic == "/joint_states"
    assert {n: r.topic for n, r in m.streams.items() if n != "state"} == {
        "wrench": "/ft_sensor", "bgr": "/camera/bgr", "camera": "/camera/color/image_raw",
        "depth": "/camera/depth/image_raw", "depth32": "/camera/depth32", "audio": "/audio/audio",
        "mic": "/mic/audio_stamped", "pose": "/ee_pose"}
    assert "#   /camera/color/image_raw/compressed" in text and "the compressed copy" in text
    assert "JointState, 20 messages" in text and '# [streams.state_velocity]' in text
    assert msbot("import", "rosbag", bag, "--print-spec") == 0
    spec = parse_task(capsys.readouterr().out)
    assert spec.state.names == JOINT_NAMES and spec.action_vector.mode == "position"
    assert set(spec.modalities) == {"wrench", "bgr", "camera", "depth", "depth32", "audio", "mic"}
    assert spec.sources["rosbag"]["steps"] == "/arm/joint_command"
    assert msbot("import", "rosbag", bag, tmp_path / "ds") == 0
    out = capsys.readouterr().out
    assert "imported 1 episodes" in out and "--print-spec" in out
    with Episode(only_episode(tmp_path / "ds")) as ep:
        assert ep.spec.source == spec.source
        assert ep.streams["camera"].count == 10 and ep.streams["pose"].kind == "pose"
        assert np.allclose(ep.action_values(), truth.commands)


def test_split_by_topic(tmp_path):
    topics, truth = scene("ros1", starts=(0.3, 0.65))
    bag = write_bag(tmp_path / "take", "ros1", topics)
    (tmp_path / "map.toml").write_text('[steps]\ntopic = "/arm/joint_command"\n[episodes]\n'
                                       'split_topic = "/episode_start"\n'
                                       '[streams.state]\ntopic = "/joint_states"\n'
                                       '[streams.rgb]\ntopic = "/camera/color/image_raw"\n')
    r = import_rosbag([bag], tmp_path / "ds", RosbagImportConfig(map=str(tmp_path / "map.toml")))
    assert catalog_ids(tmp_path / "ds") == ["take-000", "take-001"]
    assert any("steps before the first /episode_start" in n for n in r.notes)
    cut = [T0 + int(0.3e9), T0 + int(0.65e9)]
    steps = []
    for eid, (lo, hi) in zip(("take-000", "take-001"), [(cut[0], cut[1]), (cut[1], T0 + 10**10)]):
        with Episode(tmp_path / "ds" / "episodes" / f"{eid}.mcap") as ep:
            t = [s.t_ns for s in ep.read("action")]
            assert all(lo <= x < hi for x in t) and [m.message["step"] for m in ep.read("action")][0] == 0
            steps.append(len(t))
            assert all(lo - HEADER_LAG_NS <= x < hi for x in ep.vectors("state")[0])
    assert steps == [sum(cut[0] <= t < cut[1] for t in truth.command_t), sum(t >= cut[1] for t in truth.command_t)]


def test_split_by_gaps(tmp_path):
    topics, truth = scene("sqlite3", seconds=2.0, gaps=[(0.55, 1.35)])
    bag = write_bag(tmp_path / "take", "sqlite3", topics)
    (tmp_path / "map.toml").write_text('[steps]\ntopic = "/arm/joint_command"\n[episodes]\ngap_s = 0.5\n'
                                       '[streams.state]\ntopic = "/joint_states"\n')
    import_rosbag([bag], tmp_path / "ds", RosbagImportConfig(map=str(tmp_path / "map.toml")))
    assert catalog_ids(tmp_path / "ds") == ["take-000", "take-001"]
    before = [t for t in truth.command_t if t < T0 + 10**9]
    after = [t for t in truth.command_t if t > T0 + 10**9]
    for eid, cmds in (("take-000", before), ("take-001", after)):
        with Episode(tmp_path / "ds" / "episodes" / f"{eid}.mcap") as ep:
            assert [s.t_ns for s in ep.read("action")] == cmds
            t = ep.vectors("state")[0]   # from gap_s / 2 before the first step to gap_s / 2 after the last
            assert t.min() >= cmds[0] - 0.25e9 - HEADER_LAG_NS and t.max() <= cmds[-1] + 0.25e9


def test_receive_times_rate_grid_and_next_action(tmp_path):
    """time = "receive" for every stream but one; steps on a 5 Hz grid of /joint_states whose action is the
    position the next step reaches (no command topic)."""
    topics, truth = scene("mcap")
    bag = write_bag(tmp_path / "take", "mcap", topics)
    (tmp_path / "map.toml").write_text(
        'time = "receive"\n[steps]\ntopic = "/joint_states"\naction = "next"\nrate_hz = 5\ntime = "header"\n'
        '[streams.state]\ntopic = "/joint_states"\n'
        '[streams.wrench]\ntopic = "/ft_sensor"\ntime = "header"\n')
    import_rosbag([bag], tmp_path / "ds", RosbagImportConfig(map=str(tmp_path / "map.toml")))
    with Episode(only_episode(tmp_path / "ds")) as ep:
        assert ep.vectors("state")[0].tolist() == [t + HEADER_LAG_NS for t in truth.joint_t]
        assert ep.vectors("wrench")[0].tolist() == truth.joint_t
        grid = [truth.joint_t[0] + k * 200_000_000 for k in range(5)]
        assert [s.t_ns for s in ep.read("action")] == grid
        reached = [truth.joints[4 * (k + 1)] for k in range(4)] + [truth.joints[16]]
        assert np.allclose(ep.action_values(), reached)
        assert ep.spec.control_hz == 5.0 and ep.meta["sensors"]["state"]["time"] == "receive"


def test_rerun_resumes_and_redoes_a_killed_episode(tmp_path, monkeypatch):
    bags = []
    for name in ("a", "b", "c"):
        topics, _ = scene("ros1", seconds=0.5)
        bags.append(write_bag(tmp_path / name, "ros1", topics))
    ds = tmp_path / "ds"
    assert import_rosbag(bags[:1], ds).episodes == 1
    # the same command again, with one more bag: nothing duplicated
    r = import_rosbag(bags[:2], ds)
    assert (r.episodes, r.skipped) == (1, 1) and catalog_ids(ds) == ["a", "b"]
    # Ctrl-C in the middle of an episode: nothing registered, nothing in episodes/
    from collector.interchange import rosbag_import
    real = rosbag_import._StreamWriter.write
    calls = []

    def interrupted(self, *a):
        calls.append(1)
        if len(calls) == 20:
            raise KeyboardInterrupt
        return real(self, *a)
    monkeypatch.setattr(rosbag_import._StreamWriter, "write", interrupted)
    with pytest.raises(KeyboardInterrupt):
        import_rosbag(bags, ds)
    assert catalog_ids(ds) == ["a", "b"] and not (ds / "episodes" / "c.mcap").exists()
    monkeypatch.setattr(rosbag_import._StreamWriter, "write", real)
    # what a kill -9 leaves: a half-written file in .importing/, redone by the next run
    (ds / STAGING).mkdir(exist_ok=True)
    (ds / STAGING / "c.mcap.partial").write_bytes(b"\x89MCAP0\r\n half an episode")
    r = import_rosbag(bags, ds)
    assert (r.episodes, r.skipped) == (1, 2) and catalog_ids(ds) == ["a", "b", "c"]
    assert not (ds / STAGING).exists()
    with Episode(ds / "episodes" / "c.mcap") as ep:
        assert ep.recording["status"] == "imported" and ep.streams["action"].count == 5


def bad_bag_with_bayer(tmp_path) -> Path:
    m = Msgs("ros1")
    frame = m.image(T0, "bayer_rggb8", rgb_frame(0)[..., 0].copy())
    joints = m.joints(T0, JOINT_NAMES, [0, 0, 0])
    return write_bag(tmp_path / "bayer", "ros1", {"/cam": ("sensor_msgs/msg/Image", [(T0, frame)]),
                                                  "/joint_states": ("sensor_msgs/msg/JointState", [(T0, joints)])})


BAD_MAPS = {
    "missing topic": ('[steps]\ntopic = "/arm/joint_command"\n[streams.rgb]\ntopic = "/nope"\n',
                      "field 'streams.rgb.topic': no topic '/nope'"),
    "type not converted": ('[steps]\ntopic = "/arm/joint_command"\n[streams.info]\ntopic = "/audio/audio_info"\n',
                           "field 'streams.info.topic': /audio/audio_info is audio_common_msgs/msg/AudioInfo, "
                           "which msbot does not convert"),
    "unknown field": ('[steps]\ntopic = "/arm/joint_command"\n[streams.rgb]\ntopic = "/camera/bgr"\ncolour = 1\n',
                      "field 'streams.rgb.colour': unknown field"),
    "no steps": ('[streams.rgb]\ntopic = "/camera/bgr"\n', "field 'steps': is missing"),
    "not TOML": ("[steps\n", "not valid TOML"),
    "reserved name": ('[steps]\ntopic = "/arm/joint_command"\n[streams.action]\ntopic = "/joint_states"\n',
                      "field 'streams.action'"),
    "depth named rgb": ('[steps]\ntopic = "/arm/joint_command"\n[streams.rgb]\ntopic = "/camera/depth32"\n',
                        "field 'streams.rgb': 'rgb' names a image stream"),
    "encoding of another kind": ('[steps]\ntopic = "/arm/joint_command"\n[streams.cam]\ntopic = "/camera/bgr"\n'
                                 'encoding = "delta"\n', "field 'streams.cam.encoding'"),
    "jpeg re-encoded": ('[steps]\ntopic = "/arm/joint_command"\n[streams.cam]\n'
                        'topic = "/camera/color/image_raw/compressed"\nencoding = "h264"\n',
                        "field 'streams.cam.encoding': /camera/color/image_raw/compressed holds jpeg frames"),
    "joint not in the bag": ('[steps]\ntopic = "/arm/joint_command"\nnames = ["wrist"]\n[streams.state]\n'
                             'topic = "/joint_states"\n', "field 'steps.names'"),
    "field of a wrench": ('[steps]\ntopic = "/arm/joint_command"\n[streams.ft]\ntopic = "/ft_sensor"\n'
                          'field = "effort"\n', "field 'streams.ft.field': only a JointState has fields"),
    "tf frame missing": ('[steps]\ntopic = "/arm/joint_command"\n[streams.pose]\ntf = ["world", "camera"]\n',
                         "field 'streams.pose.tf': no frame 'camera'"),
    "split topic missing": ('[steps]\ntopic = "/arm/joint_command"\n[episodes]\nsplit_topic = "/start"\n'
                            '[streams.state]\ntopic = "/joint_states"\n', "field 'episodes.split_topic'"),
    "bad unit": ('[steps]\ntopic = "/arm/joint_command"\nunits = "furlong"\n[streams.state]\n'
                 'topic = "/joint_states"\n', "field 'steps.units': 'furlong' is not a unit"),
}


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    topics, _ = scene("ros1", seconds=0.3)
    return write_bag(tmp_path_factory.mktemp("small") / "take", "ros1", topics)


@pytest.mark.parametrize("case", sorted(BAD_MAPS))
def test_bad_map_is_one_line(case, small_bag, tmp_path, msbot, capsys):
    text, expected = BAD_MAPS[case]
    (tmp_path / "map.toml").write_text(text)
    assert msbot("import", "rosbag", small_bag, tmp_path / "ds", "--map", tmp_path / "map.toml") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("msbot: error: ") and str(tmp_path / "map.toml") in err
    assert expected in err, err
    assert not (tmp_path / "ds").exists()


def test_bad_bags_are_one_line(tmp_path, small_bag, msbot, capsys):
    (tmp_path / "notes.txt").write_text("not a bag")
    (tmp_path / "broken.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 40)
    (tmp_path / "folder").mkdir()
    (tmp_path / "spec.toml").write_text((DATA / "specs" / "so101_pick.toml").read_text())
    cases = [((tmp_path / "notes.txt", tmp_path / "ds"), "notes.txt: not a ROS bag"),
             ((tmp_path / "broken.bag", tmp_path / "ds"), "broken.bag: not a readable ROS bag"),
             ((tmp_path / "folder", tmp_path / "ds"), "folder: not a ROS 2 bag (no metadata.yaml"),
             ((tmp_path / "missing.bag", tmp_path / "ds"), "missing.bag: no such file"),
             ((bad_bag_with_bayer(tmp_path), tmp_path / "ds", "--map", tmp_path / "bayer.toml"),
              "/cam: image encoding 'bayer_rggb8' is not one msbot converts"),
             ((small_bag, tmp_path / "ds", "--task", tmp_path / "spec.toml"),
              "spec.toml: [action] has 6 elements; the steps (/arm/joint_command) have 3"),
             ((DATA / "rosbag1-ubiquity-fiducials-images" / "aruco_images.bag", tmp_path / "ds"),
              "aruco_images.bag: no topic gives control steps"),
             ((switching_bag(tmp_path), tmp_path / "ds"),
              f"switch.bag: /camera/image_raw at {T0 + 10**8} ns: image encoding 'bayer_rggb8' is not one")]
    (tmp_path / "bayer.toml").write_text('[steps]\ntopic = "/joint_states"\n[streams.cam]\ntopic = "/cam"\n')
    for argv, expected in cases:
        assert msbot("import", "rosbag", *argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("msbot: error: ") and expected in err, err
        assert not list((tmp_path / "ds").glob("episodes/*")) and not list((tmp_path / "ds").glob(".importing/*"))
        assert not (tmp_path / "ds").exists() or catalog_ids(tmp_path / "ds") == []


def switching_bag(tmp_path) -> Path:
    """A camera whose second frame is in an encoding msbot does not convert: found while writing the episode."""
    m = Msgs("ros1")
    frames = [(T0, m.image(T0, "rgb8", rgb_frame(0))), (T0 + 10**8, m.image(T0 + 10**8, "bayer_rggb8",
                                                                           rgb_frame(1)[..., 0].copy()))]
    joints = [(T0 + k * 10**8, m.joints(T0 + k * 10**8, JOINT_NAMES, [k, 0, 0])) for k in range(3)]
    return write_bag(tmp_path / "switch", "ros1", {"/camera/image_raw": ("sensor_msgs/msg/Image", frames),
                                                   "/joint_states": ("sensor_msgs/msg/JointState", joints)})


def test_a_spec_of_ones_own(tmp_path, small_bag, msbot, capsys):
    """--task: the starting spec with the stages named is accepted and stored; the rerun with it resumes."""
    assert msbot("import", "rosbag", small_bag, "--print-spec") == 0
    text = capsys.readouterr().out.replace('"stage_1", "stage_2", "stage_3"', '"reach", "grasp"')
    (tmp_path / "mine.toml").write_text(text)
    for _ in range(2):
        assert msbot("import", "rosbag", small_bag, tmp_path / "ds", "--task", tmp_path / "mine.toml") == 0
    assert "(1 already there)" in capsys.readouterr().out
    with Episode(only_episode(tmp_path / "ds")) as ep:
        assert ep.spec.stages == ("reach", "grasp")


def test_image_encodings():
    m, rgb = Msgs("sqlite3"), rgb_frame(3)
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)])
    for enc, pixels in (("rgb8", rgb), ("bgr8", rgb[..., ::-1]), ("rgba8", rgba), ("bgra8", rgba[..., [2, 1, 0, 3]])):
        assert np.array_equal(image_array(m.image(0, enc, np.ascontiguousarray(pixels), pad=3), "x")[1], rgb), enc
    kind, mono = image_array(m.image(0, "mono8", rgb[..., 0].copy()), "x")
    assert kind == "image" and np.array_equal(mono, np.repeat(rgb[..., :1], 3, axis=2))
    big = m.image(0, "16UC1", np.arange(12, dtype=">u2").reshape(3, 4))
    big.is_bigendian = 1
    assert image_array(big, "x")[1].tolist() == np.arange(12).reshape(3, 4).tolist()
    assert metres_to_mm(np.array([np.nan, -1, 0.0015, 70.0, np.inf])).tolist() == [0, 0, 2, 65535, 0]
    with pytest.raises(UserError, match="holds 4 bytes"):
        image_array(m.Image(header=m.header(0), height=2, width=2, encoding="rgb8", is_bigendian=0, step=6,
                            data=np.zeros(4, np.uint8)), "x")


def test_chain_info_changepoint_export(full, tmp_path, msbot, capsys):
    """An imported dataset reads as any other: msbot info, change points, msbot export mcap."""
    _, _, src, _ = full
    ds = tmp_path / "ds"
    shutil.copytree(src, ds)
    assert msbot("info", ds, "--json") == 0
    info = json.loads(capsys.readouterr().out)
    assert info["count"] == 1 and info["episodes"][0]["n_steps"] == 10
    assert msbot("info", only_episode(ds)) == 0
    # an annotator's labels, then the export carries them as /stage
    with Dataset(ds) as d:
        d.catalog.add_revision("take", [0] * 4 + [1] * 3 + [2] * 3, "human", "ann")
    assert msbot("export", "mcap", ds, tmp_path / "out", "--split", "100/0") == 0
    with Episode(only_episode(tmp_path / "out")) as copy, Episode(only_episode(ds)) as ep:
        assert [m.message["stage"] for m in copy.read("stage")] == [0] * 4 + [1] * 3 + [2] * 3
        assert {n: s.count for n, s in copy.streams.items() if n != "stage"} == \
            {n: s.count for n, s in ep.streams.items()}
    capsys.readouterr()
    assert msbot("label", "changepoint", ds) == 0
    with Dataset(ds) as d:
        made = d.catalog.revisions("take", source="changepoint")
    assert made and len(made[-1].labels) == 10


# ---------------------------------------------------------------- the public bags in tests/data

REAL = {   # bag -> (steps topic, {stream: topic}) the starting map should give
    "rosbag1-deepen-grade-synthetic/sample_ros1.bag":
        ("/joint_command", {"state": "/joint_states", "gripper": "/gripper/joint_states"}),
    "rosbag2-deepen-grade-synthetic-db3":
        ("/joint_command", {"state": "/joint_states", "gripper": "/gripper/joint_states"}),
    "mcap-ros2-deepen-grade-synthetic/sample.mcap":
        ("/joint_command", {"state": "/joint_states", "gripper": "/gripper/joint_states"}),
    "mcap-ros2-kalanos-tiny-synthetic/mcap_tiny.mcap":
        ("/cmd_vel", {"state": "/joint_states", "rgb": "/camera/wrist/image_raw"}),
    "rosbag1-fetch-calibration-jointstate/calibration_poses.bag":
        ("calibration_joint_states", {"state": "calibration_joint_states"}),
}


@pytest.mark.parametrize("name", sorted(REAL))
def test_public_bags_with_the_starting_map(name, tmp_path, msbot, capsys):
    """Each public bag imports with no hand-written map; every stream holds the messages rosbags reads from
    the bag, at their header stamps where they have them, else their receive times."""
    path = DATA / name
    steps_topic, streams = REAL[name]
    m = parse_map(print_map(path))
    assert m.steps.topic == steps_topic and {n: r.topic for n, r in m.streams.items()} == streams
    parse_task(print_spec(path))
    import_rosbag([path], tmp_path / "ds")
    with Bag(path) as bag, Episode(only_episode(tmp_path / "ds")) as ep:
        expected = {"action": steps_topic, **streams}
        for stream, topic in expected.items():
            got = [(rt, msg) for _, rt, msg in bag.messages([topic])]
            stamps = [msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec if hasattr(msg, "header") else 0
                      for _, msg in got]
            timed = stamps if all(stamps) else [rt for rt, _ in got]
            assert ep.meta["sensors"][stream]["time"] == ("header" if all(stamps) else "receive")
            assert ep.times(stream).tolist() == sorted(timed), stream
        if "calibration" in name:   # no command topic: a step's action is the next measured position
            positions = [np.asarray(msg.position) for _, _, msg in bag.messages([steps_topic])]
            assert np.allclose(ep.action_values(), positions[1:] + positions[-1:])
        if "kalanos" in name:
            frame = ep.read("rgb")[0].value
            first = bag.first("/camera/wrist/image_raw")
            assert frame.shape == (first.height, first.width, 3)
        n_steps = len(ep.times("action"))
    capsys.readouterr()
    assert msbot("info", tmp_path / "ds", "--json") == 0
    assert json.loads(capsys.readouterr().out)["episodes"][0]["n_steps"] == n_steps


def test_public_bag_print_maps_are_sensible(msbot, capsys):
    """What --print-map says about bags it cannot map whole: the 3-byte "JPEG" frames of the deepen bag are not
    images, the fiducials bag's one real JPEG is, and it has nothing to take steps from."""
    assert msbot("import", "rosbag", DATA / "rosbag1-deepen-grade-synthetic" / "sample_ros1.bag", "--print-map") == 0
    text = capsys.readouterr().out
    assert "/camera/image_raw  (sensor_msgs/msg/CompressedImage, 100 messages" in text
    assert "not a decodable JPEG" in text
    assert msbot("import", "rosbag", DATA / "rosbag1-ubiquity-fiducials-images" / "aruco_images.bag",
                 "--print-map") == 0
    text = capsys.readouterr().out
    assert "jpeg 1280x960, kept as it is" in text and "# [steps]" in text
    assert "/raspicam_node/camera_info" in text
    assert msbot("import", "rosbag", DATA / "mcap-ros2-deepen-grade-synthetic" / "sample.mcap", "--print-map") == 0
    assert '# tf = ["base_link", "camera_link"]' in capsys.readouterr().out


def test_static_pair_and_another_clock(tmp_path):
    """A frame pair only /tf_static joins gives one pose, at the first step; header stamps on another clock (sim
    time) are said in a note."""
    (tmp_path / "map.toml").write_text('[steps]\ntopic = "/joint_command"\n'
                                       '[streams.pose]\ntf = ["base_link", "camera_link"]\n')
    import_rosbag([DATA / "mcap-ros2-deepen-grade-synthetic" / "sample.mcap"], tmp_path / "ds",
                  RosbagImportConfig(map=str(tmp_path / "map.toml")))
    with Episode(only_episode(tmp_path / "ds")) as ep:
        (pose,) = ep.read("pose")
        assert pose.t_ns == ep.times("action")[0] and pose.message.frame_id == "base_link"
    m = Msgs("ros1")
    sim = [(T0 + i * 10**8, m.joints(10**9 + i * 10**8, JOINT_NAMES, [i, 0, 0])) for i in range(5)]
    bag = write_bag(tmp_path / "sim", "ros1", {"/joint_states": ("sensor_msgs/msg/JointState", sim)})
    r = import_rosbag([bag], tmp_path / "ds2")
    assert any("header stamps are -1699999999 s from its receive times" in n and 'time = "receive"' in n
               for n in r.notes), r.notes
