"""Renaming and merging a task's stages from the workbench, in a real headless Chromium against a live server: a
confirmation first, then every tab showing the task follows; old revisions keep their own stages."""
import re

import pytest

from collector import Dataset
from viewer_testkit import ARTIFACTS, choose, open_episode, page_for, scrub, text_field

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def browser():
    from viewer_testkit import launch_browser
    yield from launch_browser()


def stages_folder(page):
    page.get_by_text("Stages", exact=True).first.click()
    page.get_by_text("Task peg_insertion:", exact=False).first.wait_for()


def change(page, what, name):
    choose(page, "Change", what)
    text_field(page, "Stage name").fill(name)
    page.get_by_role("button", name="Apply to every episode…").click()


def test_rename_and_merge_stages_with_a_confirmation(browser, viewer, dataset):
    page, other = page_for(browser, viewer), page_for(browser, viewer, annotator="bob")
    open_episode(other, "peg-0")
    open_episode(page, "peg-0")
    stages_folder(page)
    page.get_by_text("the spec's stages", exact=False).first.wait_for()

    change(page, "rename rotating", "turning")
    page.get_by_text("Rename a stage in all 1 episodes?").wait_for()            # nothing is changed before this
    page.get_by_text("Stages after: first_insertion > turning > second_insertion").wait_for()
    with Dataset(dataset) as ds:
        assert ds.catalog.stage_chain("peg_insertion") == {}
    page.get_by_role("button", name="Rename a stage").click()
    page.get_by_text(re.compile(r"Done.*renamed rotating to turning")).first.wait_for()
    page.get_by_text("peg_insertion: renamed rotating to turning in every episode").first.wait_for()   # notice
    # the other tab on the episode is told, and its boundary menu names the new stage
    other.get_by_text("alice renamed rotating to turning (task peg_insertion)").first.wait_for()
    other.get_by_label("Boundary", exact=True).click()
    other.get_by_role("option", name="1: first_insertion > turning", exact=True).wait_for()
    other.keyboard.press("Escape")

    change(page, "merge turning + second_insertion", "finish")
    page.get_by_text("Merge two stages in all 1 episodes?").wait_for()
    page.get_by_role("button", name="Merge two stages").click()
    page.get_by_text(re.compile(r"stages now first_insertion > finish \(version 2\)")).first.wait_for()
    # the edit has one boundary now: move it and save; the revision is written under the merged stages
    scrub(page, 9)
    page.get_by_role("button", name="Move boundary to current step").click()
    page.get_by_text(re.compile(r"boundaries 9 ·")).first.wait_for()
    page.get_by_role("button", name="Save revision").click()
    page.get_by_text(re.compile(r"Saved revision #\d+")).wait_for()
    with Dataset(dataset) as ds:
        assert ds.stage_vocabulary("peg_insertion").stages == ("first_insertion", "finish")
        rev = ds.catalog.newest("peg-0", "human")
        assert rev.vocabulary == 2 and rev.labels == [0] * 9 + [1] * 26
        truth = ds.catalog.newest("peg-0", "truth")
        assert ds.stage_names(truth) == ("first_insertion", "rotating", "second_insertion")   # as written
        assert max(truth.labels) == 2 and max(ds.catalog.labels_in(truth)) == 1             # read merged

    # a change that cannot be made is said on the page, and nothing changes
    choose(page, "Change", "rename finish")
    text_field(page, "Stage name").fill("")
    page.get_by_role("button", name="Apply to every episode…").click()
    page.get_by_text("Not changed: enter the stage's new name", exact=False).first.wait_for()
    with Dataset(dataset) as ds:
        assert max(ds.catalog.stage_chain("peg_insertion")) == 2
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "viewer-stages.png"))
    page.context.close()
    other.context.close()
