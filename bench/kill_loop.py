"""kill -9 a mixed catalog writer again and again, then check that every acknowledged write is in the catalog and
in a catalog rebuilt from the journal alone, with ids, parents and reviews.

    .venv/bin/python bench/kill_loop.py [--kills 50]

The writer (tests/collector/mixed_writer.py) saves human revisions based on the newest one, reviews, and batches of
rule and change-point revisions, and prints one line per write only after it returned. Target: 100 % of
acknowledged writes restored.
"""
from __future__ import annotations

import argparse
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "collector"))

from collector.progress import track  # noqa: E402
from test_durability import WRITER, acks, assert_acknowledged, dump, make_dataset, rebuild_from_journal  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=50)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(tmp) / "ds", n=6)
        acked, kills = [], 0
        for i in track(range(args.kills), "kill -9 loop"):
            p = subprocess.Popen([*WRITER, str(root), str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
            time.sleep(rng.uniform(0.45, 1.5))
            p.send_signal(signal.SIGKILL)
            out, _ = p.communicate()
            kills += p.returncode == -signal.SIGKILL
            acked += acks(out)
        live = dump(root)
        assert_acknowledged(live, acked)
        rebuilt = rebuild_from_journal(root)
        assert_acknowledged(rebuilt, acked)
    kinds = {}
    for a in acked:
        kinds[a.get("source", a["op"])] = kinds.get(a.get("source", a["op"]), 0) + 1
    revs = rebuilt["revisions"]
    ids = {r[0] for r in revs}
    print(f"{kills} of {args.kills} writers killed by SIGKILL mid-loop; {len(acked)} writes acknowledged "
          f"({', '.join(f'{n} {k}' for k, n in sorted(kinds.items()))})")
    print(f"restored: 100% of them in the live catalog and in one rebuilt from the journal alone [target 100%]; "
          f"live == rebuilt: {live == rebuilt}; {len(revs)} revisions "
          f"({sum(r[5] is not None for r in revs)} with parents, every parent present: "
          f"{all(r[5] in ids for r in revs if r[5] is not None)}), {len(rebuilt['reviews'])} reviews")


if __name__ == "__main__":
    main()
