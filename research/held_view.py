"""Which view drives a decision: replay a closed-loop episode through its policy with one modality held still.

    python research/held_view.py RUN [--episode K | --failed K] [--steps N] [--eval in]

Replays episode K of RUN's evaluation (RUN/eval/NAME/dataset), or its K-th failed one, through the policy once as
recorded and once per modality with that modality's frames replaced by the episode's first frame (the view before
anything moved or touched). Prints the last N steps: the state from the simulator's truth (peg: dx, dy, dz of the
tip from the hole; pouring: poured mass), the action and probabilities as recorded, and the action and top
probability with each view held, and per modality the share of steps whose action changed.
"""
from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset  # noqa: E402
from trainer.infer import Policy, replay  # noqa: E402


def held(episode, modality: str):
    """The episode as replay reads it, with every frame of `modality` replaced by its first."""
    read_many = episode.read_many

    def patched(streams, *args):
        data = read_many(streams, *args)
        if data.get(modality):
            first = data[modality][0].value
            data[modality] = [types.SimpleNamespace(t_ns=s.t_ns, value=first, message=getattr(s, "message", None))
                              for s in data[modality]]
        return data
    return types.SimpleNamespace(read_many=patched, read=lambda s, *a: patched([s], *a)[s], streams=episode.streams,
                                 meta=episode.meta)


def state(truth) -> str:
    s = truth.value["state"]
    if "peg_tip_m" in s:
        tip, base = s["peg_tip_m"], s["base_m"]
        return "dx {:+.2f} dy {:+.2f} dz {:+.2f} cm".format(*(100 * (np.array(tip[:3]) - np.array(base[:3]))))
    return f"poured {s.get('poured_mass_g', float('nan')):.1f} g"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--episode", type=int, default=0, help="the K-th episode of the evaluation (catalog order)")
    which.add_argument("--failed", type=int, help="the K-th episode that did not succeed")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--eval", default="in", help="the evaluation's name (RUN/eval/NAME)")
    args = ap.parse_args()
    root = args.run / "eval" / args.eval / "dataset"
    if not root.is_dir():
        print(f"held_view: error: {root}: no evaluation dataset (run msbot eval first)", file=sys.stderr)
        return 2
    policy = Policy.load(args.run, "best", "cpu", precision="fp32")
    names = [a.name for a in policy.spec.actions]
    with Dataset(root) as ds:
        rows = ds.catalog.episodes()
        if args.failed is not None:
            failed = failed_ids(ds, rows)
            rows = [r for r in rows if r.id in failed]
            k = args.failed
        else:
            k = args.episode
        if not 0 <= k < len(rows):
            print(f"held_view: error: --{'failed' if args.failed is not None else 'episode'} {k}: "
                  f"{len(rows)} to choose from", file=sys.stderr)
            return 2
        row = rows[k]
        with ds.open(row.id) as ep:
            truth, recorded = ep.read("truth"), ep.actions()
            runs = {"as recorded": replay(policy, ep)}
            probs = {"as recorded": np.array([s.probs for s in policy.analysis])}
            for m in policy.kinds:
                runs[m] = replay(policy, held(ep, m))
                probs[m] = np.array([s.probs for s in policy.analysis])
    base = np.array(runs["as recorded"])
    print(f"{row.id}: {len(recorded)} steps; the replay chooses the recorded action on "
          f"{np.mean(base == np.array(recorded)):.1%} of them")
    for m in policy.kinds:
        print(f"  {m} held: the action changes on {np.mean(np.array(runs[m]) != base):.1%} of the steps")
    for i in range(max(1, len(base) - args.steps), len(base)):
        p = probs["as recorded"][i]
        line = f"{i:4d} {state(truth[i - 1])}  {names[base[i]]:>5} ({' '.join(f'{x:.2f}' for x in p)})"
        for m in policy.kinds:
            a = runs[m][i]
            line += f" | {m} held: {names[a]} {probs[m][i][a]:.2f}"
        print(line)
    return 0


def failed_ids(ds, rows) -> set:
    """Episodes whose last truth is not the task's last stage (an episode that ended short of its goal)."""
    out = set()
    for r in rows:
        with ds.open(r.id) as ep:
            truth = ep.read("truth")
            if truth and truth[-1].value["stage"] < r.num_stages - 1:
                out.add(r.id)
    return out


if __name__ == "__main__":
    sys.exit(main())
