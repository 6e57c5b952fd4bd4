"""Scoring one label source against another: frame accuracy (matching steps over all steps, pooled over episodes as
the paper counts it, 10,521 / 10,552), the error of each stage boundary in steps, and the action-segmentation
metrics: segmental F1@{10,25,50} and the Edit score (Lea et al. 2017, as MS-TCN computes them). The reference of each
episode is the newest revision of the reference source; so is the labelling being scored. A source is a label source
(rule, llm, human, truth, changepoint) or human:NAME, the newest human revision authored by NAME."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from collector.errors import UserError
from collector.format.catalog import SOURCES
from collector.format.stages import boundaries_from_labels

TAUS = (0.10, 0.25, 0.50)   # IoU thresholds of F1@10, F1@25, F1@50


def segments(labels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Maximal runs of one label: (label, start, end) arrays, end exclusive."""
    a = np.asarray(labels, dtype=np.int64)
    if len(a) == 0:
        return a, a, a
    starts = np.flatnonzero(np.r_[True, a[1:] != a[:-1]])
    return a[starts], starts, np.r_[starts[1:], len(a)]


def segment_counts(labels, reference, tau: float) -> tuple[int, int, int]:
    """(TP, FP, FN) of the predicted segments at IoU threshold tau. As in MS-TCN: each predicted segment, in order,
    takes the same-label reference segment it overlaps best; it is a true positive if that IoU is >= tau and that
    reference segment is not matched yet, else a false positive. Unmatched reference segments are false negatives."""
    pl, ps, pe = segments(labels)
    rl, rs, re = segments(reference)
    if len(rl) == 0:
        return 0, len(pl), 0
    inter = np.clip(np.minimum(pe[:, None], re[None]) - np.maximum(ps[:, None], rs[None]), 0, None)
    union = np.maximum(pe[:, None], re[None]) - np.minimum(ps[:, None], rs[None])  # exact wherever inter > 0
    iou = np.where(pl[:, None] == rl[None], inter / union, 0.0)
    matched = np.zeros(len(rl), bool)
    for row in iou:
        j = int(np.argmax(row))
        if row[j] >= tau and not matched[j]:
            matched[j] = True
    tp = int(matched.sum())
    return tp, len(pl) - tp, len(rl) - tp


def f1(tp: int, fp: int, fn: int) -> float:
    """F1 in percent: 2PR / (P + R) = 2TP / (2TP + FP + FN); 100 when there is nothing on either side."""
    return 100.0 if tp + fp + fn == 0 else 200.0 * tp / (2 * tp + fp + fn)


def edit_score(labels, reference) -> float:
    """(1 - Levenshtein distance between the segment label sequences / the longer one's length) * 100."""
    a, b = segments(labels)[0], segments(reference)[0]
    if max(len(a), len(b)) == 0:
        return 100.0
    d = np.arange(len(b) + 1)             # distances from a[:i] to every prefix of b, one row at a time
    for i, x in enumerate(a, 1):
        prev, d = d, np.empty_like(d)
        d[0] = i
        for j in range(1, len(b) + 1):
            d[j] = min(prev[j] + 1, d[j - 1] + 1, prev[j - 1] + (x != b[j - 1]))
    return (1.0 - d[-1] / max(len(a), len(b))) * 100.0


def _tau_key(tau: float) -> str:
    return str(round(tau * 100))


@dataclass
class EpisodeScore:
    episode: str
    n_steps: int
    matching: int
    boundary_errors: list[int]
    fallback: bool = False
    counts: dict[float, tuple[int, int, int]] = field(default_factory=dict)   # tau -> (TP, FP, FN)
    edit: float = 100.0

    @property
    def accuracy(self) -> float:
        return self.matching / self.n_steps if self.n_steps else 1.0

    def row(self) -> dict:
        e = self.boundary_errors
        return {"episode": self.episode, "n_steps": self.n_steps, "matching": self.matching,
                "accuracy": round(self.accuracy, 6), "boundary_errors": e,
                "mean_boundary_error": round(float(np.mean(e)), 3) if e else 0.0,
                "worst_boundary_error": int(max(e)) if e else 0, "fallback": self.fallback,
                "f1": {_tau_key(t): round(f1(*c), 3) for t, c in self.counts.items()}, "edit": round(self.edit, 3)}


def score(labels, reference, num_stages: int, episode: str = "", fallback: bool = False) -> EpisodeScore:
    a, b = np.asarray(labels), np.asarray(reference)
    if len(a) != len(b):
        raise ValueError(f"episode {episode}: {len(a)} labels against {len(b)} reference labels")
    errs = [abs(x - y) for x, y in zip(boundaries_from_labels(a, num_stages), boundaries_from_labels(b, num_stages))]
    return EpisodeScore(episode, len(a), int((a == b).sum()), [int(e) for e in errs], fallback,
                        {t: segment_counts(a, b, t) for t in TAUS}, edit_score(a, b))


def parse_source(text: str, flag: str = "--source") -> str:
    """A label source or human:NAME; anything else is one line naming the flag."""
    kind, sep, name = text.partition(":")
    if sep and kind == "human":
        if not name.strip():
            raise UserError(f"{flag} {text!r}: give the annotator's name after 'human:', e.g. human:alice")
        return text
    if sep or text not in SOURCES:
        raise UserError(f"{flag} {text!r}: expected one of {', '.join(SOURCES)}, or human:NAME (one annotator)")
    return text


def newest(ds, episode_id: str, source: str, min_vocabulary: int = 0):
    """The newest revision of a source, or of one annotator's human revisions for human:NAME (None if none), of
    those written under stage vocabulary version `min_vocabulary` or later."""
    _, sep, author = source.partition(":")
    if not sep:
        return ds.catalog.newest(episode_id, source, min_vocabulary)
    mine = [r for r in ds.catalog.revisions(episode_id, "human") if r.author == author
            and r.vocabulary >= min_vocabulary]
    return mine[-1] if mine else None   # revisions come in id order


def current_stages(ds, task: str, num_stages: int) -> tuple[dict, int, int]:
    """A task's vocabulary chain, the oldest version whose labels read in its current stages, and how many stages
    those are: every revision is scored in the current stages (renamed or merged ones read through their maps)."""
    from collector.format.stage_vocabulary import readable_from
    chain = ds.catalog.stage_chain(task)
    return chain, readable_from(chain), chain[max(chain)].size if chain else num_stages


def evaluate(ds, source: str, against: str, episodes=None) -> dict:
    """Score the newest `source` revision of every episode against its newest `against` revision, both in the
    task's current stages."""
    rows = ds.catalog.episodes()
    if episodes:
        rows = [r for r in rows if r.id in set(episodes)]
    scores, skipped, tasks = [], [], {}
    for row in rows:
        if row.task not in tasks:
            tasks[row.task] = current_stages(ds, row.task, row.num_stages)
        chain, lo, size = tasks[row.task]
        got, ref = newest(ds, row.id, source, lo), newest(ds, row.id, against, lo)
        if got is None or ref is None:
            skipped.append({"episode": row.id, "missing": source if got is None else against})
            continue
        scores.append(score(ds.catalog.labels_in(got, chain=chain), ds.catalog.labels_in(ref, chain=chain), size,
                            row.id, bool(got.info.get("fallback"))))
    return summarise(scores, source, against, skipped)


def summarise(scores: list[EpisodeScore], source: str = "", against: str = "", skipped=()) -> dict:
    """Pooled over episodes: accuracy and F1 from summed steps and TP/FP/FN; also F1 and Edit as per-episode means,
    and each boundary's (1-based: boundary k starts stage k+1) mean and worst error."""
    steps = sum(s.n_steps for s in scores)
    errs = [e for s in scores for e in s.boundary_errors]
    counts = {t: tuple(int(sum(s.counts[t][i] for s in scores)) for i in range(3)) for t in TAUS}
    per_boundary = {}
    for s in scores:
        for k, e in enumerate(s.boundary_errors):
            per_boundary.setdefault(k, []).append(e)
    return {"source": source, "against": against, "episodes": len(scores), "steps": steps,
            "matching": sum(s.matching for s in scores),
            "accuracy": round(sum(s.matching for s in scores) / steps, 6) if steps else None,
            "mean_boundary_error": round(float(np.mean(errs)), 3) if errs else None,
            "worst_boundary_error": int(max(errs)) if errs else None,
            "f1": {_tau_key(t): round(f1(*c), 3) for t, c in counts.items()} if scores else None,
            "f1_episode_mean": {_tau_key(t): round(float(np.mean([f1(*s.counts[t]) for s in scores])), 3)
                                for t in TAUS} if scores else None,
            "segments": {_tau_key(t): dict(zip(("tp", "fp", "fn"), c)) for t, c in counts.items()},
            "edit": round(float(np.mean([s.edit for s in scores])), 3) if scores else None,
            "boundaries": [{"boundary": k + 1, "episodes": len(e), "mean": round(float(np.mean(e)), 3),
                            "max": int(max(e))} for k, e in sorted(per_boundary.items())],
            "fallbacks": sum(s.fallback for s in scores),
            "rows": [s.row() for s in scores], "skipped": list(skipped)}
