"""Where closed-loop pours go wrong, read from the simulator's truth in the episodes an evaluation recorded.

    .venv/bin/python research/pour_diagnosis.py RESULTS_OR_DATASET [...]

Each argument is an evaluation's results.json (RUN/eval/NAME/results.json) or a dataset of pouring episodes (the
demonstrations, e.g. runs/t20/data/pouring: the baseline a policy imitates). Per argument, one row:

  |err|, signed   the final poured mass minus the target (g): the score, and whether pours end short or over
  spill           beads that landed beside the target cup (g)
  align           where the cup stood when the first bead left it, minus where the stream meets the target cup's
                  axis (cm; positive: stopped short of it, the side that spills), mean and spread
  slope           that stop position regressed on the target's position: 1 when the policy aligns to where the
                  target cup is, 0 when it stops at the same place whatever the target
  dry             the share of the steps from the first bead to the first tilt back at which nothing left the cup
                  (the demonstrator tilts one step further when the stream dries)
  nudges, hold    tilt steps (phi-) in that time, and its length (s)
  out@return      the mass that had left the cup at the first tilt back, minus the target (g): negative when the
                  policy starts its return early
"""
from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))



def episodes(arg: str) -> list[tuple[Path, float | None]]:
    """(episode file, target mass or None where only the truth says) for a results.json or a dataset."""
    from collector import UserError
    p = Path(arg)
    if p.suffix == ".json":
        try:
            d = json.loads(p.read_text())
            return [(p.parent / "dataset" / "episodes" / f"{e['episode_id']}.mcap",
                     float(e["setting"]["target_mass_g"])) for e in d["episodes"]]
        except (OSError, ValueError, KeyError, TypeError) as e:   # JSONDecodeError is a ValueError
            raise UserError(f"{p}: not a pouring evaluation's results.json ({type(e).__name__})") from None
    return [(Path(f), None) for f in sorted(glob.glob(str(p / "episodes" / "*.mcap")))]


def one(path: Path, target: float | None, phi_minus: int, hz: float) -> dict:
    from collector.format.episode import Episode
    from sim.pouring import POUR_LEAD   # the stream meets the target's axis this far right of the cup (cm)
    with Episode(path) as ep:
        truth, actions = ep.truth(), np.asarray(ep.actions())
    st = [t["state"] for t in truth]
    events = {}
    for t in truth:
        for name, at in t["events"]:
            events.setdefault(name, at)
    src = np.array([s["source_mass_g"] for s in st])
    if target is None:   # a demonstration: the demonstrator poured to within a few grams of one of the targets
        target = 40.0 if st[-1]["poured_mass_g"] < 50 else 60.0
    left = np.flatnonzero(src < src[0] - 0.4)
    f0 = int(left[0]) if len(left) else len(st) - 1
    tx = st[0]["target_x_m"] * 100
    r = {"err": st[-1]["poured_mass_g"] - target, "spill": st[-1]["spilled_mass_g"], "tx": tx,
         "x": st[f0]["pose"][0] * 100, "align": st[f0]["pose"][0] * 100 - (tx - POUR_LEAD)}
    r0 = int(round(events["return_start"] * hz)) if "return_start" in events else None
    if r0 is not None and r0 > f0:
        out = -np.diff(src)[f0:min(r0, len(src) - 1)]
        r.update(dry=float((out < 0.25).mean()) if len(out) else np.nan,
                 nudges=int((actions[f0:r0] == phi_minus).sum()), hold=(r0 - f0) / hz,
                 out_at_return=src[0] - src[min(r0, len(src) - 1)] - target)
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sources", nargs="+", help="results.json files or datasets of pouring episodes")
    a = ap.parse_args()
    from collector import UserError, load_task
    spec = load_task("pouring")
    names = [x.name for x in spec.actions]
    print(f"{'source':58s} {'n':>3s} {'|err|':>6s} {'signed':>7s} {'spill':>6s} {'align (sd)':>12s} {'slope':>6s} "
          f"{'dry':>5s} {'nudges':>6s} {'hold':>5s} {'out@return':>10s}")
    try:
        for arg in a.sources:
            rows = [one(p, t, names.index("phi-"), spec.control_hz) for p, t in episodes(arg)]
            if not rows:
                raise UserError(f"{arg}: no pouring episodes")
            col = {k: np.array([r.get(k, np.nan) for r in rows], float) for k in set().union(*rows)}
            slope = np.polyfit(col["tx"], col["x"], 1)[0] if np.ptp(col["tx"]) > 0 else np.nan
            label = arg if len(arg) <= 58 else "…" + arg[-57:]
            print(f"{label:58s} {len(rows):3d} {np.abs(col['err']).mean():6.2f} {col['err'].mean():+7.2f} "
                  f"{col['spill'].mean():6.2f} {col['align'].mean():+6.2f} ({col['align'].std():.2f}) {slope:6.2f} "
                  f"{np.nanmean(col.get('dry', np.nan)):5.2f} {np.nanmean(col.get('nudges', np.nan)):6.1f} "
                  f"{np.nanmean(col.get('hold', np.nan)):5.1f} {np.nanmean(col.get('out_at_return', np.nan)):+10.2f}")
    except UserError as e:
        print(f"pour_diagnosis: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
