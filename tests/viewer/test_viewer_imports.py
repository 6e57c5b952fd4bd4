"""Other people's data end to end: every public sample in tests/data imported with no hand-written spec or map, into
one dataset (a task each), labelled by change points, opened in the workbench in Chromium with every camera
showing, and exported to LeRobot v3.0 (bench/lerobot_check.py --tasks imported loads those exports in lerobot)."""
import json
import re
from pathlib import Path

import numpy as np
import pytest
from viewer_testkit import STREAM_IMG, launch_browser, page_for, received_picture, wait_for

from collector import Dataset
from collector.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"
# (command, source, the cameras its first episode holds, export options)
SOURCES = [
    ("lerobot", DATA / "lerobot-v30-so101-nimicurtis-ros2conv", ["wrist"], []),      # a real SO-101, AV1
    ("lerobot", DATA / "lerobot-v21-lerobot-0.3.3-so101", ["front", "wrist"], []),    # v2.1 as lerobot wrote it
    ("rosbag", DATA / "mcap-ros2-kalanos-tiny-synthetic" / "mcap_tiny.mcap", ["rgb"], []),   # ROS 2: images, joints
    ("rosbag", DATA / "rosbag1-fetch-calibration-jointstate" / "calibration_poses.bag", [],  # ROS 1: 15 joints at
     ["--fps", "1"]),                                                                        # poses a minute apart
    ("rosbag", DATA / "rosbag2-deepen-grade-synthetic-db3", [], []),                  # ROS 2 sqlite3
    ("msbot-code", DATA / "msbot-code" / "data" / "pour", ["rgb", "tactile"], []),    # the MS-Bot code's own takes
    ("msbot-code", DATA / "msbot-code" / "data" / "peg", ["rgb", "tactile", "depth_jet"], []),   # its JET picture
]


def msbot(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("others") / "ds"
    firsts = []   # per source: (its task, its first episode)
    for command, src, _, _ in SOURCES:
        known = set(episode_ids(root))
        assert msbot("import", command, src, root) == 0, src
        new = [e for e in episode_ids(root) if e not in known]
        with Dataset(root) as ds:
            firsts.append((ds.catalog.episode(new[0]).task, sorted(new)[0]))
    assert msbot("label", "changepoint", root) == 0
    with Dataset(root) as ds:
        rows = ds.catalog.episodes()
        assert all("changepoint" in ds.catalog.sources(r.id) for r in rows)
    return root, rows, firsts


def episode_ids(root):
    if not root.exists():
        return []
    with Dataset(root) as ds:
        return [r.id for r in ds.catalog.episodes()]


def test_every_source_exports_to_lerobot(imported, tmp_path):
    root, rows, firsts = imported
    for (_, src, _, options), (task, _) in zip(SOURCES, firsts):
        out = tmp_path / task
        assert msbot("export", "lerobot", root, out, "--task", task, "--split", "1/0", "--labels", "changepoint",
                     *options) == 0, src
        info = json.loads((out / "meta/info.json").read_text())
        assert info["total_episodes"] == sum(r.task == task for r in rows)
        assert info["features"]["observation.stage"]["dtype"] == "int64"


@pytest.fixture(scope="module")
def browser():
    yield from launch_browser()


def test_the_workbench_shows_every_camera_of_every_source(browser, imported):
    from viewer.app import Viewer, ViewerConfig
    from viewer.media import EpisodeMedia
    root, _, firsts = imported
    viewer = Viewer(root, ViewerConfig(host="127.0.0.1", port=0, annotator="alice"))
    try:
        page = page_for(browser, viewer, size=(1280, 800))
        with Dataset(root) as ds:
            for (_, src, cameras, _), (_, eid) in zip(SOURCES, firsts):
                media = EpisodeMedia(ds.path_of(ds.catalog.episode(eid)))
                try:
                    assert set(cameras) <= set(media.visual), src   # (and a tile for each the spec lacks)
                    for s in cameras:   # each camera's first frame decodes to a picture, not a blank
                        assert media.view(s, 0).std() > 1, (src, s)
                finally:
                    media.close()
                before = received_picture(page) if cameras and page.locator(STREAM_IMG).count() else None
                page.locator(f"tr[data-episode='{eid}']").click()
                page.get_by_text(re.compile(r"step 0 / \d+")).first.wait_for()
                if cameras:
                    for s in cameras:
                        page.get_by_text(re.compile(rf"(^|· ){s}( ·|$)")).first.wait_for()

                    def shown():   # this episode's picture, not the one before
                        p = received_picture(page)
                        new = before is None or p.shape != before.shape or not np.array_equal(p, before)
                        return p.shape[0] > 10 and new and [p]
                    assert wait_for(shown)[0].std() > 5, src
        assert page.locator(".mantine-Notification-root", has_text="Cannot").count() == 0
        page.context.close()
    finally:
        viewer.stop()
