"""A 3000-episode dataset: rule labelling time, and the viewer's episode table and episode open in a real browser.

    .venv/bin/python bench/catalog_scale.py                       # 3000 episodes
    .venv/bin/python bench/catalog_scale.py --episodes 300        # smaller check
    .venv/bin/python bench/catalog_scale.py --baseline-src DIR    # also time `label rules` of an older checkout
                                                                  # (e.g. a git worktree) on a copy, same run

Targets: at 3000 episodes `msbot label rules` <= 15 s, the episode table <= 1 s and an episode open
<= 1 s in Chromium. Figures are medians of --repeats runs.
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from collector import Dataset, load_task  # noqa: E402
from collector.progress import progress  # noqa: E402
from collector.record.synthetic import make_episode  # noqa: E402
from viewer_speed import ARGS, CHROMIUM, PROBE, sign_in  # noqa: E402


def build(root: Path, n: int) -> list[str]:
    """n small pouring episodes (12 s, 60 steps, tiny frames: the catalog's scale, not the sensors', is measured)."""
    spec = load_task("pouring")
    ids = [a.id for a in spec.actions]
    out = []
    with Dataset(root, create=True) as ds, progress() as bar:
        task = bar.add_task(f"writing {n} episodes", total=n, status="")
        for start in range(0, n, 200):
            with ds.catalog.batch():
                for k in range(start, min(n, start + 200)):
                    actions = [ids[(s // 7 + k) % len(ids)] for s in range(60)]
                    row = make_episode(ds, spec, actions, episode_id=f"pour-{k:05d}", seed=k, size=(16, 12),
                                       rates={"rgb": 1.0, "tactile": 1.0, "audio": 1.0})
                    out.append(row.id)
                    bar.advance(task)
    return out


def label_rules(root: Path, src: Path = ROOT) -> float:
    env = {**os.environ, "PYTHONPATH": str(src)}
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "collector.cli", "label", "rules", str(root)], capture_output=True,
                       text=True, env=env, cwd=src)
    if r.returncode != 0:
        raise SystemExit(f"label rules failed: {r.stderr.strip()}")
    return time.perf_counter() - t


def bare_viser_load(browser, repeats: int) -> list[float]:
    """Navigation until a bare Viser page shows one markdown: the page-load floor of any Viser app here."""
    import viser
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.on_client_connect(lambda c: c.gui.add_markdown("bare viser page"))
    out = []
    try:
        for _ in range(repeats):
            page = browser.new_page()
            t = time.perf_counter()
            page.goto(f"http://127.0.0.1:{server.get_port()}")
            page.get_by_text("bare viser page").wait_for(timeout=60_000)
            out.append(time.perf_counter() - t)
            page.close()
    finally:
        server.stop()
    return out


def browser_times(root: Path, ids: list[str], repeats: int) -> dict[str, list[float]]:
    from playwright.sync_api import sync_playwright

    from viewer.app import Viewer, ViewerConfig
    t = {"load": [], "table": [], "after_gui": [], "open": [], "floor": []}
    viewer = Viewer(root, ViewerConfig(port=0, annotator="bench"))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            for k in range(repeats):
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.add_init_script(PROBE)
                start = time.perf_counter()
                page.goto(viewer.url)
                page.get_by_text("Episodes", exact=True).wait_for(timeout=60_000)
                gui = time.perf_counter() - start
                page.get_by_text(f"of {len(ids)}", exact=False).first.wait_for(timeout=60_000)
                page.locator(".msbot-episodes").first.wait_for(timeout=60_000)
                table = time.perf_counter() - start
                t["load"].append(gui)
                t["table"].append(table)
                t["after_gui"].append(table - gui)
                sign_in(page, "bench")
                page.evaluate("window.__msbot.expect = 1")
                page.get_by_label("Episode", exact=True).click()
                page.get_by_role("option", name=ids[3 + k], exact=True).click()
                page.wait_for_function("window.__msbot.lat.length >= 1", timeout=60_000)
                t["open"].append(page.evaluate("window.__msbot.lat[0]") / 1000)
                page.close()
            t["floor"] = bare_viser_load(browser, repeats)
            browser.close()
    finally:
        viewer.stop()
    return t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-src", type=Path, help="an older checkout whose `label rules` to time on a copy")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        t = time.perf_counter()
        ids = build(root, args.episodes)
        print(f"built {args.episodes} episodes in {time.perf_counter() - t:.1f} s")
        baseline = None
        if args.baseline_src:
            copy = Path(tmp) / "baseline"
            shutil.copytree(root, copy)
            baseline = label_rules(copy, args.baseline_src.resolve())
        runs = []
        for k in range(args.repeats):   # the first run adds the revisions; later ones find them unchanged
            runs.append(label_rules(root))
        b = browser_times(root, ids, args.repeats)

    def med(xs):
        return f"median {statistics.median(xs):.2f} s of {', '.join(f'{x:.2f}' for x in xs)}"
    print(f"label rules, first run (stores {args.episodes} revisions): {runs[0]:.1f} s   [target <= 15]")
    if len(runs) > 1:
        print(f"label rules, re-runs (nothing changes): median {statistics.median(runs[1:]):.1f} s")
    if baseline is not None:
        print(f"label rules of {args.baseline_src} on a copy, same run: {baseline:.1f} s "
              f"({baseline / runs[0]:.1f}x the first run here)")
    print(f"episode table after the page's controls appear: {med(b['after_gui'])}   [target <= 1]")
    print(f"episode table from navigation: {med(b['table'])} (page load to controls {med(b['load'])}; "
          f"a bare Viser page in the same browser: {med(b['floor'])})")
    print(f"episode open in Chromium (click to first frame decoded): {med(b['open'])}   [target <= 1]")


if __name__ == "__main__":
    main()
