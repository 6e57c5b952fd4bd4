"""Labelling full-size episodes: `msbot label rules` and `msbot label changepoint` over 3000 simulated pouring takes
with every stream at the simulator's full sizes, against the code before the steps files, in the same run.

    .venv/bin/python bench/label_speed.py                       # 3000 episodes, 3 runs of each
    .venv/bin/python bench/label_speed.py --episodes 300 --repeats 1      # a quick look
    .venv/bin/python bench/label_speed.py --baseline-src DIR    # the baseline from another checkout

Records --distinct scripted pouring episodes of 30 s (rgb 640x480 @ 30 Hz, tactile 400x300 @ 15 Hz, 44.1 kHz audio,
pose, actions and truth @ 5 Hz: the simulator's defaults), hard-links them into one dataset's episodes/ until it
holds --episodes files (the disk holds only the distinct ones) and registers each link as an episode of its own
(`Dataset.register(link, episode_id=its name)`: the file's metadata names the take it recorded, which all its links
share). Every timed run starts from the same catalog (copied back before it), so each stores one new revision per
episode, and is a whole `msbot` process: this checkout's, and the baseline's (by default `git archive` of the commit
before collector/format/steps.py was added), alternating. Both must store the same labels. Target: <= 30 s each
for 3000 episodes.

All links share a few files, so the baseline reads them from the page cache: a real dataset of 3000 distinct takes
(20 GB here) would read them from disk, slower still. The steps files are the dataset's own, one per link.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from collector import Dataset, load_task  # noqa: E402
from collector.progress import progress  # noqa: E402
from collector.record.scripted import record_scripted  # noqa: E402

TARGET_S = 30.0
SETTINGS = ({"initial_mass_g": 90, "target_mass_g": 60}, {"initial_mass_g": 120, "target_mass_g": 60})
LABELLERS = {"rules": "rule", "changepoint": "changepoint"}


def record(root: Path, n: int, seconds: float) -> list[Path]:
    """n scripted pouring takes at the simulator's full sensor sizes, each up to `seconds` long."""
    spec = load_task("pouring")
    out = []
    with Dataset(root, create=True) as ds:
        for k in range(n):
            row = record_scripted(ds, spec, spec.resolve_params(SETTINGS[k % len(SETTINGS)]), seed=1 + k,
                                  max_seconds=seconds)
            path = ds.path_of(row)
            print(f"  recorded {row.id}: {row.duration_s:.1f} s, {row.n_steps} steps, "
                  f"{path.stat().st_size / 1e6:.1f} MB")
            out.append(path)
    return out


def build(root: Path, sources: list[Path], n: int) -> float:
    """A dataset of n hard links to the sources, each registered under its own name; returns the seconds
    registering took."""
    ds = Dataset(root, create=True)
    links = []
    for k in range(n):
        link = ds.episodes_dir / f"pour-{k:05d}.mcap"
        os.link(sources[k % len(sources)], link)
        links.append(link)
    t = time.perf_counter()
    with progress() as bar:
        task = bar.add_task(f"registering {n} episodes", total=n, status="")
        for start in range(0, n, 200):
            with ds.catalog.batch():   # one journal commit per 200, as a rebuild or an import does
                for link in links[start:start + 200]:
                    ds.register(link, episode_id=link.stem)
                    bar.advance(task)
    took = time.perf_counter() - t
    ds.close()
    return took


def snapshot(root: Path, keep: Path):
    db = sqlite3.connect(root / "catalog.sqlite")
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    keep.mkdir()
    for name in ("catalog.sqlite", "journal.jsonl"):
        shutil.copy2(root / name, keep / name)


def restore(root: Path, keep: Path):
    for ext in ("-wal", "-shm"):
        (root / f"catalog.sqlite{ext}").unlink(missing_ok=True)
    for name in ("catalog.sqlite", "journal.jsonl"):
        shutil.copy2(keep / name, root / name)


def label(root: Path, method: str, src: Path, profile: Path | None = None) -> float:
    """Seconds one `msbot label METHOD` process takes, with the code of checkout `src`."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    pre = ["-m", "cProfile", "-o", str(profile)] if profile else []
    t = time.perf_counter()
    r = subprocess.run([sys.executable, *pre, "-m", "collector.cli", "label", method, str(root)],
                       capture_output=True, text=True, env=env, cwd=src)
    took = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"label {method} ({src}) failed: {r.stderr.strip()[-2000:]}")
    return took


def stored(root: Path, source: str) -> dict:
    with Dataset(root) as ds:
        return {r.episode_id: (r.labels, r.author, r.info) for r in ds.catalog.revisions(source=source)}


def baseline_tree(rev: str | None, into: Path) -> tuple[Path, str]:
    """The checkout before the steps files, exported with `git archive`."""
    if rev is None:
        added = subprocess.run(["git", "log", "--diff-filter=A", "--format=%H", "--", "collector/format/steps.py"],
                               cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
        if not added:
            raise SystemExit("no commit adds collector/format/steps.py here; name the baseline with --baseline REV")
        rev = f"{added[-1]}^"
    sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    into.mkdir()
    archive = subprocess.Popen(["git", "archive", sha], cwd=ROOT, stdout=subprocess.PIPE)
    subprocess.run(["tar", "-x", "-C", str(into)], stdin=archive.stdout, check=True)
    if archive.wait() != 0:
        raise SystemExit(f"git archive {sha} failed")
    return into, sha


def show_profile(path: Path, top: int = 25):
    import pstats
    pstats.Stats(str(path)).sort_stats("tottime").print_stats(top)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--distinct", type=int, default=4, help="distinct takes recorded (default 4)")
    ap.add_argument("--seconds", type=float, default=30.0, help="length of each take (default 30)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of each labeller with this checkout")
    ap.add_argument("--baseline-repeats", type=int, default=3, help="timed runs of each with the baseline")
    ap.add_argument("--baseline", help="git revision of the baseline (default: before the steps files)")
    ap.add_argument("--baseline-src", type=Path, help="a checkout to use as the baseline instead")
    ap.add_argument("--profile", action="store_true", help="also profile one run of each labeller here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="label-speed-") as tmp:
        tmp = Path(tmp)
        if args.baseline_src:
            old, name = args.baseline_src.resolve(), str(args.baseline_src)
        elif not args.baseline_repeats:
            old, name = None, "none (--baseline-repeats 0)"
        else:
            old, name = baseline_tree(args.baseline, tmp / "baseline")
        print(f"recording {args.distinct} takes of up to {args.seconds:.0f} s")
        sources = record(tmp / "takes", args.distinct, args.seconds)
        root = tmp / "ds"
        reg = build(root, sources, args.episodes)
        steps_mb = sum(f.stat().st_size for f in (root / "steps").iterdir()) / 1e6
        print(f"registered {args.episodes} episodes in {reg:.1f} s ({1e3 * reg / args.episodes:.1f} ms each: "
              f"checksum, truth and steps read from every chunk); steps files {steps_mb:.1f} MB in all")
        print(f"disk: {subprocess.run(['df', '-h', str(tmp)], capture_output=True, text=True).stdout.strip()}")
        snapshot(root, tmp / "catalog-as-registered")
        results = {}
        for method, source in LABELLERS.items():
            here, there = [], []
            labels = {}
            for k in range(max(args.repeats, args.baseline_repeats)):
                for who, src, runs in (("baseline", old, there), ("here", ROOT, here)):
                    if len(runs) >= (args.baseline_repeats if who == "baseline" else args.repeats):
                        continue
                    restore(root, tmp / "catalog-as-registered")
                    runs.append(label(root, method, src))
                    print(f"  label {method} ({who}): {runs[-1]:.1f} s", flush=True)
                    if k == 0:
                        labels[who] = stored(root, source)
            same = labels["here"] == labels.get("baseline", labels["here"]) and len(labels["here"]) == args.episodes
            results[method] = (here, there, same)
            if args.profile:
                restore(root, tmp / "catalog-as-registered")
                label(root, method, ROOT, tmp / f"{method}.prof")
                print(f"profile of label {method} (this checkout):")
                show_profile(tmp / f"{method}.prof")
        print(f"\n{args.episodes} episodes ({args.distinct} distinct takes hard-linked), each run storing "
              f"{args.episodes} revisions; baseline: {name}")
        for method, (here, there, same) in results.items():
            h = statistics.median(here)
            line = (f"label {method}: {h:.1f} s (median of {', '.join(f'{x:.1f}' for x in here)})   "
                    f"[target <= {TARGET_S:.0f} s: {'met' if h <= TARGET_S else 'NOT met'}]")
            if there:
                b = statistics.median(there)
                line += (f"; baseline {b:.1f} s (median of {', '.join(f'{x:.1f}' for x in there)}): "
                         f"{b / h:.1f}x faster; labels {'identical' if same else 'DIFFER'}")
            print(line)
        if not all(same for *_, same in results.values()):
            raise SystemExit("the labels differ from the baseline's")


if __name__ == "__main__":
    main()
