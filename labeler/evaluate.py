"""Scoring one label source against another: frame accuracy (matching steps over all steps, pooled over episodes as
the paper counts it, 10,521 / 10,552) and the error of each stage boundary in steps. The reference of each episode
is the newest revision of the reference source; so is the labelling being scored."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .stages import boundaries_from_labels


@dataclass
class EpisodeScore:
    episode: str
    n_steps: int
    matching: int
    boundary_errors: list[int]
    fallback: bool = False

    @property
    def accuracy(self) -> float:
        return self.matching / self.n_steps if self.n_steps else 1.0

    def row(self) -> dict:
        e = self.boundary_errors
        return {"episode": self.episode, "n_steps": self.n_steps, "matching": self.matching,
                "accuracy": round(self.accuracy, 6), "boundary_errors": e,
                "mean_boundary_error": round(float(np.mean(e)), 3) if e else 0.0,
                "worst_boundary_error": int(max(e)) if e else 0, "fallback": self.fallback}


def score(labels, reference, num_stages: int, episode: str = "", fallback: bool = False) -> EpisodeScore:
    a, b = np.asarray(labels), np.asarray(reference)
    if len(a) != len(b):
        raise ValueError(f"episode {episode}: {len(a)} labels against {len(b)} reference labels")
    errs = [abs(x - y) for x, y in zip(boundaries_from_labels(a, num_stages), boundaries_from_labels(b, num_stages))]
    return EpisodeScore(episode, len(a), int((a == b).sum()), [int(e) for e in errs], fallback)


def evaluate(ds, source: str, against: str, episodes=None) -> dict:
    """Score the newest `source` revision of every episode against its newest `against` revision."""
    rows = ds.catalog.episodes()
    if episodes:
        rows = [r for r in rows if r.id in set(episodes)]
    scores, skipped = [], []
    for row in rows:
        got, ref = ds.catalog.newest(row.id, source), ds.catalog.newest(row.id, against)
        if got is None or ref is None:
            skipped.append({"episode": row.id, "missing": source if got is None else against})
            continue
        scores.append(score(got.labels, ref.labels, row.num_stages, row.id, bool(got.info.get("fallback"))))
    return summarise(scores, source, against, skipped)


def summarise(scores: list[EpisodeScore], source: str = "", against: str = "", skipped=()) -> dict:
    steps = sum(s.n_steps for s in scores)
    errs = [e for s in scores for e in s.boundary_errors]
    return {"source": source, "against": against, "episodes": len(scores), "steps": steps,
            "matching": sum(s.matching for s in scores),
            "accuracy": round(sum(s.matching for s in scores) / steps, 6) if steps else None,
            "mean_boundary_error": round(float(np.mean(errs)), 3) if errs else None,
            "worst_boundary_error": int(max(errs)) if errs else None,
            "fallbacks": sum(s.fallback for s in scores),
            "rows": [s.row() for s in scores], "skipped": list(skipped)}
