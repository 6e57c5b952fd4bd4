"""Driving the viewer in a real headless Chromium: the browser, a tab answering "Who is annotating?", the widgets
Viser draws without ids, and waiting for the server; and the joint-space arm the datasets of conftest.py move."""
import re
from pathlib import Path

import numpy as np
import pytest

from collector import Dataset

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"
TIMEOUT = 20_000
STREAM_IMG = "img[src^='blob:']"     # frames viser sends; the logo and icons are data: URLs
SO101 = Path(__file__).resolve().parents[1] / "data" / "specs" / "so101_pick.toml"   # a joint-space arm
JOINT_STEPS = 90


def joint_moves(n=JOINT_STEPS):
    """An SO-101 pick as joint positions per step (degrees, the gripper in percent): reach, close the gripper,
    carry, open it."""
    s = np.linspace(0, 1, n)
    gripper = np.where((s > 0.3) & (s < 0.8), 10.0, 80.0)
    return np.stack([-20 + 50 * s, 40 * np.sin(np.pi * s), 90 - 60 * s, 10 * np.cos(3 * s), 5 * s, gripper], 1)


def launch_browser():
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed")
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def page_for(browser, viewer, annotator="alice", size=(1600, 1000)):
    """A new browser tab on the viewer; it answers "Who is annotating?" with `annotator`."""
    page = browser.new_context(viewport={"width": size[0], "height": size[1]}).new_page()
    page.set_default_timeout(TIMEOUT)
    page.goto(viewer.url)
    page.get_by_text("Episodes", exact=True).wait_for()
    page.get_by_text("Who is annotating?").wait_for()
    text_field(page, "New name").fill(annotator)
    page.get_by_role("button", name="Start annotating").click()
    page.get_by_text("Who is annotating?").wait_for(state="hidden")
    close_webgl_notice(page)
    return page


def close_webgl_notice(page):
    """Headless Chromium renders WebGL in software, and Viser says so in a notification over the timelines."""
    notice = page.locator(".mantine-Notification-root", has_text="WebGL")
    try:
        notice.first.wait_for(timeout=3000)
    except Exception:
        return
    notice.first.locator("button").click()
    notice.first.wait_for(state="hidden")


def text_field(page, label):
    """Viser's text inputs carry no id for their label: take the input in the label's row."""
    return page.locator("label", has_text=re.compile(f"^{label}$")).locator(
        "xpath=ancestor::*[.//input][1]//input").first


def choose(page, label, option):
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def open_episode(page, episode_id):
    choose(page, "Episode", episode_id)
    page.get_by_text(re.compile(r"step 0 / \d+")).first.wait_for()
    page.locator(STREAM_IMG).first.wait_for()


def image_sources(page):
    return page.eval_on_selector_all(STREAM_IMG, "els => els.map(e => e.src)")


def received_picture(page):
    """The streams picture as the page holds it (the blob Viser made of the server's JPEG), decoded to RGB."""
    import base64

    import cv2
    import numpy as np
    b64 = page.evaluate(f"""async () => {{
        const img = document.querySelector("{STREAM_IMG}");
        const bytes = new Uint8Array(await (await fetch(img.src)).arrayBuffer());
        let s = ""; for (const b of bytes) s += String.fromCharCode(b);
        return btoa(s); }}""")
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def scrub(page, step):
    box = page.locator("input.mantine-NumberInput-input").first
    box.fill(str(step))
    box.press("Enter")
    page.get_by_text(re.compile(rf"step {step} / \d+")).first.wait_for()


def wait_for(predicate, timeout=10.0):
    import time
    end = time.time() + timeout
    while time.time() < end:
        got = predicate()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError("condition not met in time")


def boundaries_text(page):
    text = page.get_by_text(re.compile(r"boundaries \d+, \d+, \d+")).first.inner_text()
    return [int(x) for x in re.search(r"boundaries (\d+, \d+, \d+)", text).group(1).split(", ")]


def stage_area(page):
    """The plotting area of the stage chart, where x = step / n_steps of its width."""
    chart = page.locator(".uplot", has=page.locator(".u-title", has_text=re.compile("^stage labels$")))
    return chart.locator(".u-over").bounding_box()


def drag_boundary(page, k, step, n_steps):
    """One drag of boundary k's handle on the stage timeline to `step`."""
    handle = page.locator(".msbot-boundary").nth(k).bounding_box()
    area = stage_area(page)
    y = area["y"] + area["height"] * 0.6
    page.mouse.move(handle["x"] + handle["width"] / 2, y)
    page.mouse.down()
    page.mouse.move(area["x"] + area["width"] * step / n_steps, y, steps=6)
    page.mouse.up()


def human_revisions(dataset, episode_id):
    with Dataset(dataset) as ds:
        return ds.catalog.revisions(episode_id, "human")


def newest_id(dataset, episode_id):
    with Dataset(dataset) as ds:
        return ds.catalog.revisions(episode_id)[-1].id
