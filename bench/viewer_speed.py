"""Viewer speed, measured in a real browser: time to open a 60 s episode with the paper's sensor set (RGB and depth
640×480 at 30 Hz, tactile 400×300 at 15 Hz, 44.1 kHz audio) and the latency from a key press on the timeline until
the streams' picture (one composite image of every stream) has been replaced and decoded (95th percentile).

    .venv/bin/python bench/viewer_speed.py            # 60 s episode, 100 scrubs
    .venv/bin/python bench/viewer_speed.py --quick    # 10 s episode, 20 scrubs (checks the bench works)

Targets (issue 6): open <= 1 s, image update <= 100 ms p95.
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


def make_dataset(root: Path, seconds: float) -> str:
    spec = load_task("pouring")
    ds = Dataset(root, create=True)
    eid, path = ds.new_episode_path(spec.name)
    sensors = {name: {"rate_hz": hz, "width": w, "height": h} for name, (hz, w, h) in PAPER_SENSORS.items()}
    sensors["audio"] = {"rate_hz": 44100}
    writer = EpisodeWriter(path, episode_meta(spec, spec.resolve_params({}), eid, "bench", "synthetic", sensors))
    steps = write_synthetic(writer, seconds, actions=[a.id for a in spec.actions])
    writer.close({"steps": steps})
    ds.register(path)
    ds.close()
    return eid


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


def summary(lat: list[float]) -> str:
    lat = sorted(lat)
    p95 = lat[min(len(lat) - 1, int(round(0.95 * (len(lat) - 1))))]
    return f"p50 {statistics.median(lat):.0f} ms, p95 {p95:.0f} ms, max {lat[-1]:.0f} ms over {len(lat)} scrubs"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--scrubs", type=int, default=100)
    ap.add_argument("--quick", action="store_true", help="10 s episode, 20 scrubs")
    ap.add_argument("--no-baseline", action="store_true", help="skip the bare-Viser floor measurement")
    ap.add_argument("--baseline-images", type=int, default=1,
                    help="images the bare-Viser page swaps (the viewer sends one composite picture)")
    args = ap.parse_args()
    if args.quick:
        args.seconds, args.scrubs = 10.0, 20
    from playwright.sync_api import sync_playwright

    from viewer.app import Viewer, ViewerConfig
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        t = time.perf_counter()
        eid = make_dataset(Path(tmp) / "ds", args.seconds)
        print(f"wrote a {args.seconds:.0f} s episode with the paper's sensor set in {time.perf_counter() - t:.1f} s")
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        viewer = Viewer(Path(tmp) / "ds", ViewerConfig(port=0, annotator="bench"))
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.add_init_script(PROBE)
            page.goto(viewer.url)
            page.get_by_text("Episodes", exact=True).wait_for()
            page.evaluate("window.__msbot.expect = 1")          # one picture: rgb, depth, tactile, audio
            page.get_by_label("Episode", exact=True).click()
            page.get_by_role("option", name=eid).click()
            page.wait_for_function("window.__msbot.lat.length >= 1", timeout=30_000)
            open_ms = page.evaluate("window.__msbot.lat[0]")
            lat = scrub(page, args.scrubs)[1:]
            page.close()
        finally:
            viewer.stop()
        floor = None if args.no_baseline else bare_viser(browser, args.scrubs, args.baseline_images)
        browser.close()
    print(f"episode: {args.seconds:.0f} s, {args.seconds * 5:.0f} steps, 4 image streams (rgb, depth, tactile, audio) "
          "in one composite picture")
    print(f"open (click to every first frame decoded, in the browser): {open_ms:.0f} ms   [target <= 1000]")
    print(f"scrub -> every image updated: {summary(lat)}   [target p95 <= 100]")
    if floor:
        print(f"floor on this machine (bare Viser page swapping {args.baseline_images} 480×360 image(s)): "
              f"{summary(floor)}")


if __name__ == "__main__":
    main()
