"""The viewer driven through a real headless Chromium against a live server on loopback."""
import re
from pathlib import Path

import numpy as np
import pytest

from collector import Dataset, load_task
from collector.record.synthetic import BANDS
from viewer_testkit import (ARTIFACTS, JOINT_STEPS, SO101, TIMEOUT, boundaries_text, choose, drag_boundary,
                            human_revisions, image_sources, launch_browser, newest_id, open_episode, page_for,
                            received_picture, scrub, text_field, wait_for)

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def browser():
    yield from launch_browser()


def test_open_scrub_move_boundary_and_save(browser, viewer, dataset):
    page = page_for(browser, viewer)
    base = newest_id(dataset, "pour-0")
    open_episode(page, "pour-0")
    # every stream of the pouring task is in one picture: rgb, tactile and the audio spectrogram
    wait_for(lambda: len(image_sources(page)) == 1)
    page.get_by_text("rgb · tactile · audio", exact=False).first.wait_for()        # the picture's caption
    before = image_sources(page)
    scrub(page, 22)
    after = wait_for(lambda: (s := image_sources(page)) != before and s)
    assert all(a != b for a, b in zip(after, before)), "every image changes when the timeline moves"
    page.get_by_role("button", name="Move boundary to current step").click()
    page.get_by_text(re.compile(r"boundaries 22, ")).wait_for()
    page.get_by_role("button", name="Save revision").click()
    page.get_by_text(re.compile(r"Saved revision #\d+")).wait_for()
    revs = human_revisions(dataset, "pour-0")
    assert len(revs) == 1
    rev = revs[0]
    assert rev.author == "alice" and rev.parent_id == base
    assert rev.labels.index(1) == 22 and rev.labels[:22] == [0] * 22
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "viewer-pour-0.png"))
    page.context.close()


def test_drag_boundary_then_undo_and_hotkeys(browser, viewer, dataset):
    page = page_for(browser, viewer)
    open_episode(page, "pour-0")
    text = page.get_by_text(re.compile(r"boundaries \d+, \d+, \d+")).inner_text()
    first = re.search(r"boundaries (\d+, \d+, \d+)", text).group(1)
    thumb = page.locator(".multi-slider-thumb").nth(2)
    box = thumb.bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + 60, box["y"] + box["height"] / 2, steps=5)
    page.mouse.up()
    page.get_by_text("unsaved").first.wait_for()
    dragged = re.search(r"boundaries (\d+, \d+, \d+)", page.get_by_text(re.compile("boundaries")).inner_text()).group(1)
    assert dragged != first and dragged.split(", ")[:2] == first.split(", ")[:2]
    page.get_by_role("button", name="Undo").click()
    page.get_by_text(f"boundaries {first}", exact=False).wait_for()
    # hotkeys: L steps forward, J back (focus on the page, not on an input)
    page.locator("body").click(position={"x": 700, "y": 500})
    page.keyboard.press("L")
    page.keyboard.press("L")
    page.get_by_text(re.compile(r"step 2 / ")).first.wait_for()
    page.keyboard.press("J")
    page.get_by_text(re.compile(r"step 1 / ")).first.wait_for()
    page.context.close()


def test_two_annotators_cannot_overwrite_each_other(browser, viewer, dataset):
    alice = page_for(browser, viewer)
    bob = page_for(browser, viewer, annotator="bob")
    base = newest_id(dataset, "pour-1")
    open_episode(alice, "pour-1")
    open_episode(bob, "pour-1")
    scrub(alice, 10)
    alice.get_by_role("button", name="Move boundary to current step").click()
    alice.get_by_role("button", name="Save revision").click()
    alice.get_by_text(re.compile(r"Saved revision #\d+")).wait_for()
    scrub(bob, 20)
    bob.get_by_role("button", name="Move boundary to current step").click()
    bob.get_by_role("button", name="Save revision").click()
    bob.get_by_text("Not saved: the labels changed").wait_for()       # the modal offering to reload
    revs = human_revisions(dataset, "pour-1")
    assert [r.author for r in revs] == ["alice"] and revs[0].parent_id == base
    bob.get_by_role("button", name="Reload newest labels").click()
    bob.get_by_text(re.compile("Reloaded the newest labels")).wait_for()
    bob.get_by_role("button", name="Undo").click()                    # bob's edit, re-applied on the new base
    bob.get_by_role("button", name="Save revision").click()
    bob.get_by_text(re.compile(r"Saved revision #\d+")).wait_for()
    revs = human_revisions(dataset, "pour-1")
    assert [r.author for r in revs] == ["alice", "bob"]
    assert revs[1].parent_id == revs[0].id and revs[1].labels.index(1) == 20
    ARTIFACTS.mkdir(exist_ok=True)
    bob.screenshot(path=str(ARTIFACTS / "viewer-two-annotators.png"))
    alice.context.close()
    bob.context.close()


def test_review_and_filters(browser, viewer, dataset):
    page = page_for(browser, viewer)
    open_episode(page, "peg-0")
    wait_for(lambda: len(image_sources(page)) == 1)                 # one picture: rgb, depth (colour-mapped), tactile
    text_field(page, "Note").fill("peg slipped")
    page.get_by_role("button", name="Reject").click()
    page.get_by_text("Status rejected: peg slipped").wait_for()
    with Dataset(dataset) as ds:
        row = ds.catalog.episode("peg-0")
    assert (row.status, row.note) == ("rejected", "peg slipped")
    choose(page, "Status", "rejected")
    table = page.locator(".msbot-episodes").first
    wait_for(lambda: "pour-0" not in table.inner_text())
    assert "peg-0" in table.inner_text()
    choose(page, "Status", "all")
    choose(page, "Task", "pouring")
    wait_for(lambda: "peg-0" not in table.inner_text() and "pour-1" in table.inner_text())
    page.context.close()


# ---------------------------------------------------------------- who may write

def ws_connect(port, origin=None, cookie=None):
    """A WebSocket handshake with the viewer as a script outside the page would make it."""
    from websockets.sync.client import connect
    return connect(f"ws://127.0.0.1:{port}/", origin=origin, additional_headers={"Cookie": cookie} if cookie else None,
                   subprotocols=["viser-v" + __import__("viser").__version__], open_timeout=5)


def refused_status(fn):
    from websockets.exceptions import InvalidStatus
    try:
        fn().close()
    except InvalidStatus as e:
        return e.response.status_code
    return None


def counts(dataset):
    with Dataset(dataset) as ds:
        return (len(ds.catalog.revisions()),
                ds.catalog.db.execute("SELECT COUNT(*) FROM reviews").fetchone()[0])


def test_foreign_origins_and_hosts_are_refused(browser, viewer, dataset):
    port, before = viewer.port, counts(dataset)
    assert refused_status(lambda: ws_connect(port, origin="http://evil.example")) == 403
    assert refused_status(lambda: ws_connect(port)) == 403                                   # no Origin at all
    import http.client
    rebound = http.client.HTTPConnection("127.0.0.1", port, timeout=5)   # DNS rebinding: another site's name
    rebound.putrequest("GET", "/", skip_host=True)
    rebound.putheader("Host", f"evil.example:{port}")
    rebound.endheaders()
    assert rebound.getresponse().status == 403
    rebound.close()
    assert refused_status(lambda: ws_connect(port, origin=f"http://127.0.0.1:{port}")) is None   # its own page
    # a page served by another local origin opens a WebSocket to the viewer from inside Chromium
    import http.server
    import threading
    evil_page = f"""<script>window.result = 'pending';
        const ws = new WebSocket('ws://127.0.0.1:{port}/', ['viser-v{__import__("viser").__version__}']);
        ws.onopen = () => window.result = 'open'; ws.onerror = () => window.result = 'refused';</script>"""

    class Evil(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            body = evil_page.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Evil)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        page = browser.new_context().new_page()
        page.goto(f"http://127.0.0.1:{srv.server_address[1]}/")
        page.wait_for_function("window.result !== 'pending'", timeout=TIMEOUT)
        assert page.evaluate("window.result") == "refused"
        page.context.close()
    finally:
        srv.shutdown()
        srv.server_close()
    assert viewer.guard.refused >= 4 and counts(dataset) == before


@pytest.fixture
def lan_viewer(dataset):
    """The viewer bound beyond loopback (all interfaces; the test reaches it on 127.0.0.1), two annotators."""
    from viewer.app import Viewer, ViewerConfig
    v = Viewer(dataset, ViewerConfig(host="0.0.0.0", port=0, annotators=("bob", "carol")))
    yield v
    v.stop()


def test_beyond_loopback_a_token_is_needed_and_names_the_annotator(browser, lan_viewer, dataset):
    import urllib.error
    import urllib.request
    port = lan_viewer.port
    local = {who: url.replace(lan_viewer.url, f"http://127.0.0.1:{port}") for who, url in lan_viewer.urls.items()}
    assert set(local) == {"bob", "carol"} and all("?token=" in u for u in local.values())
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5)
    assert e.value.code == 401
    origin = f"http://127.0.0.1:{port}"
    assert refused_status(lambda: ws_connect(port, origin=origin)) == 401                   # same origin, no token
    assert refused_status(lambda: ws_connect(port, origin=origin, cookie="msbot_viewer_token=guess")) == 401
    before = counts(dataset)
    page = browser.new_context(viewport={"width": 1600, "height": 1000}).new_page()
    page.set_default_timeout(TIMEOUT)
    page.goto(local["bob"])
    page.get_by_text("Episodes", exact=True).wait_for()
    assert "token" not in page.url                                  # the token moved into a cookie
    field = text_field(page, "Annotator")
    assert field.input_value() == "bob" and field.is_disabled()     # saves carry the token's name
    open_episode(page, "pour-0")
    scrub(page, 12)
    page.get_by_role("button", name="Move boundary to current step").click()
    page.get_by_role("button", name="Save revision").click()
    page.get_by_text(re.compile(r"Saved revision #\d+")).wait_for()
    assert [r.author for r in human_revisions(dataset, "pour-0")] == ["bob"]
    assert counts(dataset)[0] == before[0] + 1
    page.context.close()


def test_a_failed_save_is_shown_on_the_page(browser, viewer, dataset):
    page = page_for(browser, viewer)
    open_episode(page, "pour-1")
    scrub(page, 15)
    page.get_by_role("button", name="Move boundary to current step").click()
    journal = Path(dataset) / "journal.jsonl"
    aside = journal.with_name("journal.aside")
    journal.rename(aside)
    journal.mkdir()                                                 # the journal cannot be written
    try:
        page.get_by_role("button", name="Save revision").click()
        page.get_by_text(re.compile("Not saved")).first.wait_for()
        page.get_by_text(re.compile("cannot write")).first.wait_for()
    finally:
        journal.rmdir()
        aside.rename(journal)
    assert human_revisions(dataset, "pour-1") == []
    page.get_by_role("button", name="Save revision").click()        # writable again: the same edit saves
    page.get_by_text(re.compile(r"Saved revision #\d+")).wait_for()
    assert len(human_revisions(dataset, "pour-1")) == 1
    page.context.close()


# ---------------------------------------------------------------- any robot: a joint-space arm

def chart(page, title):
    return page.locator(".uplot", has=page.locator(".u-title", has_text=re.compile(f"^{re.escape(title)}")))


def test_a_joint_space_episode_shows_every_camera_and_its_vectors(browser, joint_viewer, joint_dataset):
    """so101-0: front in AV1 as imported, wrist JPEG, a 6-joint action and state; so101-1 lacks its wrist camera."""
    page = page_for(browser, joint_viewer, size=(1280, 800))
    page.locator("tr[data-episode='so101-0']").click()
    page.get_by_text(re.compile(rf"step 0 / {JOINT_STEPS - 1}")).first.wait_for()
    page.get_by_text("front · wrist", exact=False).first.wait_for()
    picture = wait_for(lambda: (p := received_picture(page)).shape[0] > 10 and [p])[0]   # not the 3x4 placeholder
    tile_h = picture.shape[0] // 2                                       # two cameras: one above the other
    for k in range(2):      # each camera's tile shows its own frame: the band of its colour, left of a grey field
        tile = picture[k * tile_h:(k + 1) * tile_h].astype(int)
        tile_w = tile.shape[1]
        band = tile[tile_h // 2, tile_w // 8]
        assert np.abs(band - BANDS[k]).max() < 40, (k, band)
        assert tile[tile_h // 2, tile_w // 2].max() > 20                 # the field: step 0's grey (40), not black
    names = load_task(SO101).action_vector.names
    for title in ("action", "state"):
        legend = chart(page, title).locator(".u-legend").inner_text()
        assert all(name in legend for name in names), (title, legend)
    page.get_by_text("action [-20.0, 0.0, 90.0, 10.0, 0.00, 80.0]", exact=False).first.wait_for()   # not a name
    # the labels: drag a boundary, save a revision
    wait_for(lambda: page.locator(".msbot-boundary").count() == 3)
    seed = boundaries_text(page)
    drag_boundary(page, 1, seed[1] + 6, JOINT_STEPS)
    page.get_by_text(re.compile(rf"boundary 2 \(.*\): step {seed[1]} → {seed[1] + 6}")).first.wait_for()
    scrub(page, 46)
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "workbench-joint-space.png"))
    page.get_by_role("button", name="Save revision").click()
    page.get_by_text(re.compile(r"Saved revision #\d+")).first.wait_for()
    revs = human_revisions(joint_dataset, "so101-0")
    assert len(revs) == 1 and revs[0].labels.index(2) == seed[1] + 6
    page.get_by_role("button", name="Accept").click()
    page.get_by_text("Status accepted").first.wait_for()
    with Dataset(joint_dataset) as ds:
        assert ds.catalog.episode("so101-0").status == "accepted"
    # an episode without one of the spec's cameras opens, and says what is missing
    page.locator("tr[data-episode='so101-1']").click()
    page.get_by_text("missing from this episode (the spec lists them): wrist", exact=False).first.wait_for()
    wrist = wait_for(lambda: (p := received_picture(page)).shape[0] > 10 and
                     abs(np.median(w := p[p.shape[0] // 2:]) - 48) <= 6 and [w])[0]     # the grey placeholder
    assert (wrist > 200).any()                                          # ... saying so in white
    assert page.locator(".mantine-Notification-root", has_text="Cannot").count() == 0
    page.context.close()
