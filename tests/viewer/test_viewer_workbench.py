"""The annotators' workbench in a real headless Chromium: rows that open episodes, boundaries dragged on the stage
timeline, the keyboard loop, queues, quality columns, the layout on a laptop screen, and two annotators saving the
same episode at the same moment."""
import re

import pytest

from collector import Dataset
from viewer_testkit import (ARTIFACTS, TIMEOUT, boundaries_text, choose, close_webgl_notice, drag_boundary,
                            human_revisions, launch_browser, page_for, stage_area, wait_for)

pytestmark = pytest.mark.browser
LAPTOP = (1280, 800)


@pytest.fixture(scope="module")
def browser():
    yield from launch_browser()


@pytest.fixture
def queued(dataset):
    """The viewer's dataset with queues: alice has both pouring episodes, bob shares pour-1."""
    with Dataset(dataset) as ds:
        ds.catalog.assign([("pour-0", "alice"), ("pour-1", "alice"), ("pour-1", "bob"), ("peg-0", "bob")])
    return dataset


def test_click_a_row_drag_three_boundaries_and_save_in_six_actions(browser, viewer, queued):
    page = browser.new_context(viewport={"width": LAPTOP[0], "height": LAPTOP[1]}).new_page()
    page.set_default_timeout(TIMEOUT)
    page.goto(viewer.url)
    actions = 0
    page.get_by_role("button", name="I am alice").click()                          # 1: who is annotating
    actions += 1
    close_webgl_notice(page)                                                         # headless Chromium only
    page.locator("tr[data-episode='pour-1']").click()                               # 2: open from the table
    actions += 1
    page.get_by_text(re.compile(r"step 0 / 59")).first.wait_for()
    wait_for(lambda: page.locator(".msbot-boundary").count() == 3)
    seed = boundaries_text(page)
    targets = [seed[0] + 4, seed[1] - 3, seed[2] + 5]
    for k in (0, 2, 1):                                                              # 3-5: three drags
        drag_boundary(page, k, targets[k], 60)
        actions += 1
        page.get_by_text(re.compile(rf"boundary {k + 1} \(.*\): step {seed[k]} → {targets[k]}")).first.wait_for()
    assert boundaries_text(page) == targets
    # what the save will change is listed before it: each moved boundary and the steps relabelled
    changes = page.get_by_text(re.compile("Changes from rule #")).first
    assert changes.is_visible()
    page.get_by_text(re.compile(r"\d+ of 60 steps change stage")).first.wait_for()
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "workbench-dragged-1280x800.png"))
    page.get_by_role("button", name="Save revision").click()                       # 6: save
    actions += 1
    page.get_by_text(re.compile(r"Saved revision #\d+")).first.wait_for()
    revs = human_revisions(queued, "pour-1")
    assert len(revs) == 1 and revs[0].author == "alice"
    labels = revs[0].labels
    assert [labels.index(k + 1) for k in range(3)] == targets
    assert actions <= 10
    page.context.close()


def test_keyboard_loop_needs_no_mouse(browser, viewer, queued):
    page = page_for(browser, viewer, "alice", size=LAPTOP)
    choose(page, "Show", "my queue: left")
    page.get_by_text("Your queue (alice)").first.wait_for()
    wait_for(lambda: page.locator("tr[data-episode]").count() == 2)                # alice's two, not peg-0
    page.get_by_text(re.compile(r"^keys:|Episodes 1")).first.click()                 # focus the page, not an input
    page.keyboard.press("U")                                                         # next to do: pour-0
    page.get_by_text(re.compile(r"step 0 / 59")).first.wait_for()
    for _ in range(5):                                        # as fast as keys go: none may be lost
        page.keyboard.press("L")
    page.get_by_text(re.compile(r"step 5 / 59")).first.wait_for()
    page.keyboard.press("B")                                                         # boundary 1 to step 5
    page.get_by_text(re.compile(r"boundaries 5, ")).first.wait_for()
    page.keyboard.press("Control+S")
    page.get_by_text(re.compile(r"Saved revision #\d+")).first.wait_for()
    page.keyboard.press("A")                                                         # accept
    page.get_by_text("Status accepted").first.wait_for()
    with Dataset(queued) as ds:
        assert ds.catalog.episode("pour-0").status == "accepted"
        assert ds.catalog.newest("pour-0", "human").labels.index(1) == 5
    page.keyboard.press("U")                                                         # the rest of the queue
    wait_for(lambda: page.locator("tr[data-episode='pour-1'][style*='d0ebff']").count() == 1)
    page.get_by_text("1 of 2 done").first.wait_for()
    page.keyboard.press("R")                                                         # reject pour-1
    page.get_by_text("Status rejected").first.wait_for()
    page.keyboard.press("U")                                                         # nothing left
    page.get_by_text("Every episode of your queue is done.").first.wait_for()
    choose(page, "Show", "all episodes")
    wait_for(lambda: page.locator("tr[data-episode]").count() == 3)                # the filter reached the server
    page.get_by_role("listbox").wait_for(state="hidden")      # the dropdown closed: keys go to the page again
    # focus back on the page without a click (a click can land on a table row that a redraw moved under it)
    page.evaluate("document.activeElement && document.activeElement.blur()")
    rows = page.evaluate("Array.from(document.querySelectorAll('tr[data-episode]')).map(r => r.dataset.episode)")
    before = rows[max(rows.index("pour-1") - 1, 0)]          # the table's order (P stays on the first row)
    page.keyboard.press("P")                                                         # previous row of the table
    wait_for(lambda: page.locator(f"tr[data-episode='{before}'][style*='d0ebff']").count() == 1)
    page.keyboard.press("N")
    wait_for(lambda: page.locator("tr[data-episode='pour-1'][style*='d0ebff']").count() == 1)
    page.context.close()


def test_two_annotators_save_the_same_episode_at_the_same_moment(browser, viewer, queued):
    alice, bob = page_for(browser, viewer, "alice"), page_for(browser, viewer, "bob")
    for page, shift in ((alice, 3), (bob, -2)):
        page.locator("tr[data-episode='pour-1']").click()
        page.get_by_text(re.compile(r"step 0 / 59")).first.wait_for()
        wait_for(lambda page=page: page.locator(".msbot-boundary").count() == 3)
        seed = boundaries_text(page)
        drag_boundary(page, 1, seed[1] + shift, 60)
        page.get_by_text("unsaved").first.wait_for()
    buttons = [p.get_by_role("button", name="Save revision") for p in (alice, bob)]
    for b in buttons:                     # both clicks are dispatched before either save is answered
        b.dispatch_event("click")
    saved = wait_for(lambda: [p for p in (alice, bob) if p.get_by_text(re.compile(r"Saved revision #")).count()])
    refused = wait_for(lambda: [p for p in (alice, bob) if p.get_by_text("Not saved: the labels changed").count()])
    assert len(saved) == 1 and len(refused) == 1 and saved[0] is not refused[0]
    revs = human_revisions(queued, "pour-1")
    assert len(revs) == 1
    loser = refused[0]
    loser.screenshot(path=str(ARTIFACTS / "workbench-refused-save.png"))
    loser.get_by_role("button", name="Reload newest labels").click()
    loser.get_by_role("button", name="Undo").click()
    loser.get_by_role("button", name="Save revision").click()
    loser.get_by_text(re.compile(r"Saved revision #\d+")).first.wait_for()
    revs = human_revisions(queued, "pour-1")
    assert len(revs) == 2 and revs[1].parent_id == revs[0].id and {r.author for r in revs} == {"alice", "bob"}
    alice.context.close()
    bob.context.close()


def test_the_layout_fills_a_laptop_screen(browser, viewer, queued):
    page = page_for(browser, viewer, "alice", size=LAPTOP)
    page.locator("tr[data-episode='pour-0']").click()
    page.get_by_text(re.compile(r"step 0 / 59")).first.wait_for()
    frame = page.locator("img[src^='blob:']").first
    frame.wait_for()
    stage, save = stage_area(page), page.get_by_role("button", name="Save revision").bounding_box()
    picture = wait_for(lambda: (b := frame.bounding_box()) and b["width"] > 250 and b)
    width, height = LAPTOP
    for box in (stage, save, picture):           # the stage chart, its save button and the streams, unscrolled
        assert 0 <= box["x"] and box["x"] + box["width"] <= width + 1
        assert 0 <= box["y"] and box["y"] + box["height"] <= height + 1
    assert stage["x"] + stage["width"] <= picture["x"]                   # side by side, not on top of each other
    assert stage["width"] > 0.35 * width and picture["width"] > 0.25 * width
    page.screenshot(path=str(ARTIFACTS / "workbench-1280x800.png"))
    page.context.close()


def test_quality_issues_sort_first_and_queues_show_progress(browser, viewer, queued):
    with Dataset(queued) as ds:              # an LLM that puts every boundary 12 steps late: labels disagree
        truth = ds.catalog.newest("pour-1", "truth").labels
        ds.catalog.add_revision("pour-1", [0] * 12 + truth[:-12], "llm", "test")
    viewer.episode_changed("pour-1", None, "test")          # what a save in another tab does
    page = page_for(browser, viewer, "bob")
    table = page.locator(".msbot-episodes")
    wait_for(lambda: "labels disagree" in table.inner_text())
    page.locator("th[data-sort='issues']").click()
    wait_for(lambda: page.locator("tr[data-episode]").first.get_attribute("data-episode") == "pour-1")
    choose(page, "Show", "flagged")
    wait_for(lambda: page.locator("tr[data-episode]").count() == 1)
    choose(page, "Show", "flag: labels")
    wait_for(lambda: [r.get_attribute("data-episode") for r in page.locator("tr[data-episode]").all()] == ["pour-1"])
    choose(page, "Show", "flag: stall")
    page.get_by_text("No episodes match.").first.wait_for()
    choose(page, "Show", "my queue")
    wait_for(lambda: sorted(r.get_attribute("data-episode") for r in page.locator("tr[data-episode]").all())
             == ["peg-0", "pour-1"])
    page.get_by_text("0 of 2 done").first.wait_for()
    page.get_by_text(re.compile(r"alice 0/2 · bob 0/2")).first.wait_for()
    page.screenshot(path=str(ARTIFACTS / "workbench-queue-and-flags.png"))
    page.context.close()


def test_rows_and_handles_still_work_after_the_viewer_restarts(browser, queued):
    """The page reconnects to a restarted viewer by itself: the new session's bridge takes over, and nothing the
    page sent the old session is replayed to the new one."""
    from viewer.app import Viewer, ViewerConfig
    first = Viewer(queued, ViewerConfig(host="127.0.0.1", port=0))
    port, second = first.port, None
    try:
        page = page_for(browser, first, "alice", size=LAPTOP)
        page.locator("tr[data-episode='pour-0']").click()
        page.get_by_text(re.compile(r"step 0 / 59")).first.wait_for()
        first.stop()
        second = Viewer(queued, ViewerConfig(host="127.0.0.1", port=port))
        page.get_by_text("Who is annotating?").wait_for(timeout=30_000)
        page.get_by_role("button", name="I am alice").click()
        close_webgl_notice(page)
        assert page.get_by_text(re.compile(r"step 0 / 59")).count() == 0      # the old "open" was not replayed
        page.locator("tr[data-episode='pour-1']").click()
        page.get_by_text(re.compile(r"step 0 / 59")).first.wait_for()
        wait_for(lambda: page.locator(".msbot-boundary").count() == 3)
        seed = boundaries_text(page)
        drag_boundary(page, 0, seed[0] + 3, 60)
        page.get_by_text(re.compile(rf"boundary 1 \(.*\): step {seed[0]} → {seed[0] + 3}")).first.wait_for()
        page.context.close()
    finally:
        (second or first).stop()
