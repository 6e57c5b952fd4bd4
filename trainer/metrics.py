"""Validation metrics for the decisions that matter: the rare actions that end a stage.

Frame accuracy rewards "repeat the previous action": in pouring that scores ~90 % and never tilts the cup back. These
metrics look at what a policy must get right, teacher-forced over the validation episodes (true history and
observations at every step, the model's argmax as its prediction):

  recall[action]     the share of the steps labelled with that action that the model predicts as it
  balanced_acc       the mean recall over the actions that occur
  stage_recall[stage][action]  the recall within each stage: pouring's nudges (one phi- when the stream dries,
                     holding_still) are as rare as its stop, and the overall recall of phi- is the first tilt's
  onset[stage]       for every label boundary (a step b where stage X begins, with the action a_b taken there): the
                     predicted onset is the first step from the start of the previous stage up to b at which the
                     model predicts a_b; its error is b minus that step (0: on time; positive: early). A boundary
                     at which a_b is never predicted by b is a miss and counts the whole previous stage's length,
                     as a policy that never starts the next stage would.
  onset_err          the mean onset error in steps over every boundary (lower is better; checkpoints choose by it)
  stop[action]       for every run of a move that the demonstrator stops on purpose (run_stops: the next move
                     is another one, straight away or after a pause; a pause after which the same move resumes
                     is a hesitation, chance), e.g. the x run that ends over the peg's hole or over the target
                     cup: the predicted stop is the first step from the run's second step up to the step after it
                     at which the model predicts anything else; its error is the step after the run minus that
                     step (a move not stopped by then is a miss and counts the run's length: teacher-forced, the
                     next step's history already holds the true stop). Such decisions end no stage, so onset[]
                     misses them; a policy that stops by the run's length instead of where the hole is shows here.
  stop_err           the mean stop error in steps over those runs
"""
from __future__ import annotations

import numpy as np


def run_stops(action: np.ndarray, idle: int | None) -> list[tuple[int, int]]:
    """(start, end) of every run action[start:end] of a move, two steps or more, that the demonstrator stops on
    purpose at `end`: the next move differs from the run's, taken at `end` or after a pause there (or the episode
    ends in that pause). A pause after which the run's move resumes is a hesitation, where the demonstrator pauses
    by chance; a single step is a nudge, not a run stopped somewhere."""
    action = np.asarray(action)
    edges = [0] + [i for i in range(1, len(action)) if action[i] != action[i - 1]] + [len(action)]
    out = []
    for r, (r0, end) in enumerate(zip(edges[:-2], edges[1:-1])):
        if action[r0] == idle or end - r0 < 2:
            continue
        after = action[end] if action[end] != idle else (action[edges[r + 2]] if r + 2 < len(edges) - 1 else None)
        if after != action[r0]:
            out.append((r0, end))
    return out


def stop_flags(action: np.ndarray, episode: np.ndarray, step: np.ndarray, idle: int | None) -> np.ndarray:
    """Per sample: whether it is a stop, the `end` of a run_stops run in its episode (LossConfig.stop_weight)."""
    action, episode, step = (np.asarray(a, np.int64) for a in (action, episode, step))
    flags = np.zeros(len(action), bool)
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        rows = rows[np.argsort(step[rows])]
        for _, end in run_stops(action[rows], idle):
            flags[rows[end]] = True
    return flags


def decision_metrics(action: np.ndarray, stage: np.ndarray, episode: np.ndarray, step: np.ndarray,
                     pred: np.ndarray, action_names: list[str], stage_names: list[str],
                     idle: int | None = None) -> dict:
    """`idle`: the id of the hold action (no move), whose runs and whose interruptions are not stop decisions."""
    action, stage, episode, step, pred = (np.asarray(a, np.int64) for a in (action, stage, episode, step, pred))
    recall = {}
    for a, name in enumerate(action_names):
        hit = action == a
        if hit.any():
            recall[name] = float((pred[hit] == a).mean())
    stage_recall: dict[str, dict] = {}
    for si, sname in enumerate(stage_names):
        for a, name in enumerate(action_names):
            hit = (stage == si) & (action == a)
            if hit.any():
                stage_recall.setdefault(sname, {})[name] = float((pred[hit] == a).mean())
    onset: dict[str, list] = {}
    stops: dict[str, list] = {}
    misses = 0
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        rows = rows[np.argsort(step[rows])]
        s, a, p = stage[rows], action[rows], pred[rows]
        starts = [0] + [i for i in range(1, len(s)) if s[i] != s[i - 1]]
        for r in range(1, len(starts)):
            b, r0 = starts[r], starts[r - 1]
            found = np.flatnonzero(p[r0:b + 1] == a[b])
            if len(found):
                err = b - (r0 + int(found[0]))
            else:
                err, misses = b - r0, misses + 1
            onset.setdefault(stage_names[s[b]], []).append(err)
        for r0, end in run_stops(a, idle):
            other = np.flatnonzero(p[r0 + 1:end + 1] != a[r0])
            err = end - (r0 + 1 + int(other[0])) if len(other) else end - r0
            stops.setdefault(action_names[a[r0]], []).append(err)
    errs = [x for v in onset.values() for x in v]
    stop_errs = [x for v in stops.values() for x in v]
    return {"recall": recall, "balanced_acc": float(np.mean(list(recall.values()))) if recall else 0.0,
            "stage_recall": stage_recall,
            "onset": {k: float(np.mean(v)) for k, v in onset.items()},
            "onset_err": float(np.mean(errs)) if errs else 0.0, "onset_misses": misses,
            "boundaries": len(errs), "stop": {k: float(np.mean(v)) for k, v in stops.items()},
            "stop_err": float(np.mean(stop_errs)) if stop_errs else 0.0, "stop_runs": len(stop_errs)}
