"""Screenshot of the viewer on a trained MS-Bot's closed-loop episode: its streams beside the action and stage
timelines and the model's attention-per-modality and stage-score (gate) timelines, in headless Chromium.

    .venv/bin/python research/attention_shot.py EVAL_DATASET [--episode ID] [--step N] [--out docs/msbot-attention.png]

EVAL_DATASET is the dataset `msbot eval` writes (RUN/eval/<name>/dataset); the first episode is shown by default,
scrubbed to the middle of its holding stage when it has one.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--episode")
    ap.add_argument("--step", type=int)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "msbot-attention.png")
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    from collector import Dataset
    from viewer.app import Viewer, ViewerConfig
    from viewer_speed import sign_in
    with Dataset(a.dataset) as ds:
        rows = ds.catalog.episodes()
        row = next(r for r in rows if r.id == a.episode) if a.episode else rows[0]
        step = a.step if a.step is not None else row.n_steps // 2
    v = Viewer(a.dataset, ViewerConfig(host="127.0.0.1", port=0, annotator="viewer"))
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = b.new_context(viewport={"width": 1600, "height": 1000}).new_page()
            page.set_default_timeout(30_000)
            page.goto(v.url)
            page.get_by_text("Episodes", exact=True).wait_for()
            sign_in(page, "viewer")
            page.get_by_label("Episode", exact=True).click()
            page.get_by_role("option", name=row.id, exact=True).click()
            page.get_by_text(re.compile(r"step 0 / \d+")).first.wait_for()
            page.get_by_text("attention per modality", exact=False).first.wait_for()
            box = page.locator("input.mantine-NumberInput-input").first
            box.fill(str(step))
            box.press("Enter")
            page.get_by_text(re.compile(rf"step {step} / \d+")).first.wait_for()
            page.wait_for_timeout(1500)
            for close in page.locator(".mantine-Notification-closeButton").all():   # "software WebGL" notice
                close.click()
            page.wait_for_timeout(500)
            a.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(a.out))
            b.close()
    finally:
        v.stop()
    print(f"{a.out}: episode {row.id}, step {step}")


if __name__ == "__main__":
    main()
