"""A writer process for the durability tests: mixed catalog writes until it is killed.

    python mixed_writer.py DATASET SEED [--ops N]

Each write is acknowledged by one JSON line on stdout, printed only after the write returned: what an annotator's
tool or a labelling run would have been told was saved. Human saves are based on the episode's newest revision
(a stale one is refused and printed as such, not acknowledged).
"""
import json
import random
import sys

from collector import Dataset, StaleRevision


def main():
    root, seed = sys.argv[1], int(sys.argv[2])
    ops = int(sys.argv[sys.argv.index("--ops") + 1]) if "--ops" in sys.argv else 10 ** 9
    rng = random.Random(seed)
    ds = Dataset(root)
    rows = ds.catalog.episodes()

    def labels(row):
        cuts = sorted(rng.sample(range(1, row.n_steps), row.num_stages - 1))
        return [sum(k >= c for c in cuts) for k in range(row.n_steps)]

    def ack(**what):
        print(json.dumps(what), flush=True)

    for _ in range(ops):
        row = rng.choice(rows)
        op = rng.random()
        if op < 0.45:
            revs = ds.catalog.revisions(row.id)
            base = revs[-1].id if revs else None
            try:
                r = ds.catalog.add_revision(row.id, labels(row), "human", f"ann{seed}", parent_id=base,
                                            expect_newest=base, info={"tool": "mixed_writer"})
            except StaleRevision:
                print(json.dumps({"stale": row.id}), flush=True)
                continue
            ack(op="revision", id=r.id, episode=row.id, source="human", labels=r.labels, parent=base)
        elif op < 0.7:
            status, note = rng.choice(["accepted", "rejected"]), f"note {seed} {rng.random():.6f}"
            ds.catalog.review(row.id, status, f"ann{seed}", note)
            ack(op="review", episode=row.id, status=status, note=note)
        else:
            out = []
            with ds.catalog.batch():   # a labelling run stores several episodes in one commit
                for r in rng.sample(rows, min(3, len(rows))):
                    rev = ds.catalog.add_revision(r.id, labels(r), rng.choice(["rule", "changepoint"]), "bot")
                    out.append(rev)
            for rev in out:
                ack(op="revision", id=rev.id, episode=rev.episode_id, source=rev.source, labels=rev.labels,
                    parent=None)
    ds.close()


if __name__ == "__main__":
    main()
