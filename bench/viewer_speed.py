"""Viewer speed, measured in a real browser, on a dataset of 300 episodes (one 60 s episode with the paper's sensor
set: RGB and depth 640×480 at 30 Hz, tactile 400×300 at 15 Hz, 44.1 kHz audio; the rest short synthetic ones, three
annotators' queues): the time until the episode list appears, the time to open the long episode from its row, the
latency from a key press on the timeline until the streams' picture (one composite image of every stream) has been
replaced and decoded, and a correction as an annotator makes it: three boundaries dragged on the stage timeline and
saved, counted in browser actions. The long episode is there twice, in the encodings before 0.2 (JPEG q90, raw
depth) and in the default ones (h264 video, depth in 5 mm steps), each opened and scrubbed in the same run; beside
the browser's figures, the server's part alone: the composite picture of a step, drawn in process for the same
keys.

    .venv/bin/python bench/viewer_speed.py            # 300 episodes, 60 s long one, 100 scrubs
    .venv/bin/python bench/viewer_speed.py --quick    # 40 episodes, 10 s, 20 scrubs (checks the bench works)

Targets: list <= 1 s, open <= 1 s, image update <= 100 ms p95, correction <= 10 browser actions.
"""
from __future__ import annotations

import argparse
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, load_task  # noqa: E402
from collector.format.episode import EpisodeWriter, episode_meta  # noqa: E402
from collector.record.synthetic import PAPER_SENSORS, write_synthetic  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
PAGE = 40   # rows of the episode table's first page
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]

# Arms a timer at every trusted key press or click; stops it when every stream image (`expect` of them) has a new,
# decoded source.
PROBE = """
window.__msbot = {t0: null, before: null, expect: 0, lat: []};
const frames = () => Array.from(document.querySelectorAll("img[src^='blob:']"));
const arm = () => { const m = window.__msbot; m.t0 = performance.now();
                    m.before = new Map(frames().map(i => [i, i.src])); };
document.addEventListener('keydown', arm, true);
document.addEventListener('click', arm, true);
const check = () => {
  const m = window.__msbot; if (m.t0 === null) return;
  const fs = frames(); if (fs.length < m.expect) return;
  if (fs.every(i => m.before.get(i) !== i.src && i.complete && i.naturalWidth > 0)) {
    m.lat.push(performance.now() - m.t0); m.t0 = null; }
};
new MutationObserver(check).observe(document, {subtree: true, childList: true, attributes: true,
                                                attributeFilter: ['src']});
document.addEventListener('load', check, true);
"""


ENCODINGS = {"before": {"rgb": "jpeg", "tactile": "jpeg", "depth": "raw"}, "default": None}


def make_dataset(root: Path, seconds: float, episodes: int) -> dict[str, str]:
    """The long episode in each of ENCODINGS, then short ones with rule labels (`episodes` in all), queued to three
    annotators. Returns {encoding set: long episode id}."""
    from collector.format.codecs import DEFAULTS
    from collector.format.assign import plan
    from collector.progress import progress
    from collector.record.synthetic import make_episode
    spec = load_task("pouring")
    ds = Dataset(root, create=True)
    ids = [a.id for a in spec.actions]
    with progress() as bar:
        task = bar.add_task("writing short episodes", total=episodes - len(ENCODINGS), status="")
        for j in range(episodes - len(ENCODINGS)):
            n = 40 + j % 30
            row = make_episode(ds, spec, [ids[(k // 5 + j) % len(ids)] for k in range(n)], size=(64, 48), seed=j)
            ds.catalog.add_revision(row.id, [min(k * spec.num_stages // n, spec.num_stages - 1) for k in range(n)],
                                    "rule", "rules")
            bar.advance(task)
    long = {}
    for name, enc in ENCODINGS.items():
        eid, path = ds.new_episode_path(spec.name)
        sensors = {s: {"rate_hz": hz, "width": w, "height": h} for s, (hz, w, h) in PAPER_SENSORS.items()}
        sensors["audio"] = {"rate_hz": 44100}
        writer = EpisodeWriter(path, episode_meta(spec, spec.resolve_params({}), eid, "bench", "synthetic", sensors))
        steps = write_synthetic(writer, seconds, actions=[a.id for a in spec.actions],
                                encodings=DEFAULTS if enc is None else enc)
        writer.close({"steps": steps})
        ds.register(path)
        n = ds.catalog.episode(eid).n_steps
        ds.catalog.add_revision(eid, [min(k * spec.num_stages // n, spec.num_stages - 1) for k in range(n)], "rule",
                                "rules")
        long[name] = eid
    ds.catalog.assign(plan([e.id for e in ds.catalog.episodes()], ["ana", "ben", "cleo"], 0.2))
    ds.close()
    return long


def server_scrub(path: Path, scrubs: int, seed: int = 0) -> list[float]:
    """The viewer's own part of a scrub, in process: the composite picture of the step the same keys reach."""
    from viewer.media import EpisodeMedia
    media = EpisodeMedia(path)
    rng, step, out = random.Random(seed), 0, []
    last = len(media.ep.times("action")) - 1
    for _ in range(scrubs):
        key = rng.choice(["ArrowRight"] * 6 + ["ArrowLeft"] * 2 + ["PageUp", "PageDown"])
        step = min(max(step + {"ArrowRight": 1, "ArrowLeft": -1, "PageUp": 10, "PageDown": -10}[key], 0), last)
        t = time.perf_counter()
        media.composite(step)
        out.append((time.perf_counter() - t) * 1000)
    return sorted(out)


def correct(page, eid: str, n_steps: int) -> tuple[int, float]:
    """Drag the three stage boundaries of an episode on its timeline and save, as an annotator does: the browser
    actions it took (a click, a drag) and the seconds from the first action to the saved revision."""
    import re
    t, actions = time.perf_counter(), 0
    page.locator(f"tr[data-episode='{eid}']").click()
    actions += 1
    page.get_by_text(re.compile(rf"step 0 / {n_steps - 1}")).first.wait_for()
    page.wait_for_function("document.querySelectorAll('.msbot-boundary').length === 3")
    chart = page.locator(".uplot", has=page.locator(".u-title", has_text=re.compile("^stage labels$")))
    for k in range(3):
        area = chart.locator(".u-over").bounding_box()
        handle = page.locator(".msbot-boundary").nth(k).bounding_box()
        y = area["y"] + area["height"] * 0.6
        page.mouse.move(handle["x"] + handle["width"] / 2, y)
        page.mouse.down()
        page.mouse.move(handle["x"] + handle["width"] / 2 + 12, y, steps=5)
        page.mouse.up()
        actions += 1
        page.get_by_text(re.compile(rf"boundary {k + 1} \(")).first.wait_for()
    page.get_by_role("button", name="Save revision").click()
    actions += 1
    page.get_by_text(re.compile(r"Saved revision #\d+")).first.wait_for()
    return actions, time.perf_counter() - t


def sign_in(page, name: str):
    """Answer the viewer's "Who is annotating?": a known name's button, or a new name."""
    page.get_by_text("Who is annotating?").wait_for()
    known = page.get_by_role("button", name=f"I am {name}")
    if known.count():
        known.click()
    else:
        page.locator("label", has_text="New name").locator("xpath=ancestor::*[.//input][1]//input").first.fill(name)
        page.get_by_role("button", name="Start annotating").click()
    page.get_by_text("Who is annotating?").wait_for(state="hidden")
    notice = page.locator(".mantine-Notification-root", has_text="WebGL")   # headless Chromium's software WebGL
    if notice.count():
        notice.first.locator("button").click()


def scrub(page, scrubs: int, seed: int = 0) -> list[float]:
    """Press timeline keys on the step slider; the browser-measured latency of each press that moved it."""
    thumb = page.get_by_role("slider").first
    thumb.focus()
    rng = random.Random(seed)
    for _ in range(scrubs):
        # mostly single steps (arrow keys), sometimes a jump (Page Up/Down)
        key = rng.choice(["ArrowRight"] * 6 + ["ArrowLeft"] * 2 + ["PageUp", "PageDown"])
        before = page.evaluate("window.__msbot.lat.length")
        thumb.press(key)
        try:
            page.wait_for_function(f"window.__msbot.lat.length > {before}", timeout=5000)
        except Exception:       # at an end of the range the key moves nothing: no images change
            page.evaluate("window.__msbot.t0 = null")
    return page.evaluate("window.__msbot.lat")


def bare_viser(browser, scrubs: int, n_images: int, size=(480, 360)) -> list[float]:
    """The same measurement on a bare Viser page that only swaps `n_images` images: the floor this machine allows."""
    import cv2
    import viser

    from collector.record.synthetic import SyntheticSource
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    pool = [cv2.resize(img, size) for img in SyntheticSource().rgb]

    def connect(client):
        slider = client.gui.add_slider("step", 0, 300, 1, 0)
        images = [client.gui.add_image(pool[k]) for k in range(n_images)]
        slider.on_update(lambda e: [setattr(im, "image", pool[(e.target.value + k) % 8])
                                    for k, im in enumerate(images)])

    server.on_client_connect(connect)
    try:
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        page.add_init_script(PROBE)
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.locator("img[src^='blob:']").first.wait_for()
        page.evaluate(f"window.__msbot.expect = {n_images}")
        lat = scrub(page, scrubs)
        page.close()
        return lat
    finally:
        server.stop()


def bare_load(browser) -> float:
    """Seconds from a page load to the one widget of a bare Viser page: the floor of any Viser app's first view."""
    import viser
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.on_client_connect(lambda client: client.gui.add_markdown("bare viser page"))
    try:
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        t = time.perf_counter()
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.get_by_text("bare viser page").wait_for()
        took = time.perf_counter() - t
        page.close()
        return took
    finally:
        server.stop()


def summary(lat: list[float]) -> str:
    lat = sorted(lat)
    p95 = lat[min(len(lat) - 1, int(round(0.95 * (len(lat) - 1))))]
    return f"p50 {statistics.median(lat):.0f} ms, p95 {p95:.0f} ms, max {lat[-1]:.0f} ms over {len(lat)} scrubs"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--scrubs", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="40 episodes, 10 s long one, 20 scrubs")
    ap.add_argument("--no-baseline", action="store_true", help="skip the bare-Viser floor measurement")
    ap.add_argument("--baseline-images", type=int, default=1,
                    help="images the bare-Viser page swaps (the viewer sends one composite picture)")
    args = ap.parse_args()
    if args.quick:
        args.seconds, args.scrubs, args.episodes = 10.0, 20, 40
    from playwright.sync_api import sync_playwright

    from viewer.app import Viewer, ViewerConfig
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        t = time.perf_counter()
        long = make_dataset(Path(tmp) / "ds", args.seconds, args.episodes)
        eid = long["default"]
        print(f"wrote {args.episodes} episodes (one {args.seconds:.0f} s with the paper's sensor set) in "
              f"{time.perf_counter() - t:.1f} s")
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        t = time.perf_counter()
        Viewer(Path(tmp) / "ds", ViewerConfig(port=0)).stop()      # the first start computes the quality flags
        first_start = time.perf_counter() - t
        viewer = Viewer(Path(tmp) / "ds", ViewerConfig(port=0))
        try:
            loads, lists, floors = [], [], []
            for _ in range(5):
                # page load to the episode table's first page, and from the page's first widget (the client is
                # up and connected) to the table; beside it, a bare Viser page's load to its one widget
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                t = time.perf_counter()
                page.goto(viewer.url)
                page.get_by_text("Episodes", exact=True).wait_for()
                up = time.perf_counter()
                page.wait_for_function(f"document.querySelectorAll('tr[data-episode]').length >= {PAGE}",
                                       timeout=30_000)
                loads.append(time.perf_counter() - t)
                lists.append(time.perf_counter() - up)
                page.close()
                floors.append(bare_load(browser))
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(viewer.url)
            sign_in(page, "ana")
            page.get_by_label("Show", exact=True).click()
            page.get_by_role("option", name="all episodes", exact=True).click()
            sorts = []
            for key in ("duration", "issues", "review", "recorded", "duration"):   # re-sort all the episodes
                t = time.perf_counter()
                page.locator(f"th[data-sort='{key}']").click()      # redrawn: the clicked header has the arrow
                page.wait_for_function(f"document.querySelector('th[data-sort={key}]').textContent.match(/[▲▼]/)",
                                       timeout=30_000)
                sorts.append(time.perf_counter() - t)
            page.close()
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.add_init_script(PROBE)
            page.goto(viewer.url)
            sign_in(page, "ana")
            page.get_by_label("Show", exact=True).click()         # signing in shows ana's queue: show them all
            page.get_by_role("option", name="all episodes", exact=True).click()
            page.evaluate("window.__msbot.expect = 1")          # one picture: rgb, depth, tactile, audio
            page.locator("th[data-sort='duration']").click()    # the long episodes to the top of the table
            opens, lats = {}, {}
            for name, e in long.items():
                page.locator(f"tr[data-episode='{e}']").wait_for()
                page.evaluate("window.__msbot.lat = []; window.__msbot.t0 = null")
                page.locator(f"tr[data-episode='{e}']").click()
                page.wait_for_function("window.__msbot.lat.length >= 1", timeout=30_000)
                opens[name] = page.evaluate("window.__msbot.lat[0]")
                lats[name] = scrub(page, args.scrubs)[1:]
            open_ms, lat = opens["default"], lats["default"]
            short = next(r for r in viewer.table() if r["id"] != eid)
            with viewer.catalog_lock:
                n_steps = viewer.ds.catalog.episode(short["id"]).n_steps
            page.locator("th[data-sort='recorded']").click()
            actions, correct_s = correct(page, short["id"], n_steps)
            page.close()
        finally:
            viewer.stop()
        floor = None if args.no_baseline else bare_viser(browser, args.scrubs, args.baseline_images)
        with Dataset(Path(tmp) / "ds") as ds:
            servers = {name: server_scrub(ds.path_of(ds.catalog.episode(e)), args.scrubs) for name, e in long.items()}
        browser.close()
    print(f"dataset: {args.episodes} episodes; long one {args.seconds:.0f} s, {args.seconds * 5:.0f} steps, 4 image "
          "streams (rgb, depth, tactile, audio) in one composite picture")
    print(f"first viewer start (computes and stores every episode's quality flags): {first_start:.1f} s")
    med = lambda xs: 1000 * statistics.median(xs)   # noqa: E731
    print(f"episode list, once the page is up (its first widget to the table's first {PAGE} rows, 5 loads): median "
          f"{med(lists):.0f} ms, max {1000 * max(lists):.0f} ms   [target <= 1000]")
    print(f"  whole page load to the table: median {med(loads):.0f} ms; a bare Viser page's load to its one widget, "
          f"same run: median {med(floors):.0f} ms (the floor; the viewer adds {med(loads) - med(floors):.0f} ms)")
    print(f"re-sorting all {args.episodes} episodes (header click to the table redrawn, 5 sorts): median "
          f"{med(sorts):.0f} ms, max {1000 * max(sorts):.0f} ms")
    print(f"open (row click to every first frame decoded, in the browser): {open_ms:.0f} ms   [target <= 1000]")
    print(f"scrub -> every image updated: {summary(lat)}   [target p95 <= 100]")
    for name in long:
        s = servers[name]
        print(f"  {name} encodings: open {opens[name]:.0f} ms; scrub {summary(sorted(lats[name]))}; the server's "
              f"composite alone p50 {statistics.median(s):.0f} ms, p95 {s[int(0.95 * (len(s) - 1))]:.0f} ms")
    print(f"correction (open from its row, drag 3 boundaries on the stage timeline, save): {actions} browser actions, "
          f"{correct_s:.1f} s   [target <= 10 actions]")
    if floor:
        print(f"floor on this machine (bare Viser page swapping {args.baseline_images} 480×360 image(s)): "
              f"{summary(floor)}")


if __name__ == "__main__":
    main()
