"""What every labeler shares: choosing episodes, reading their actions, and appending label revisions."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from collector import ControlSteps, Dataset, EpisodeError, SpecError, UserError, load_task
from collector.format.catalog import EpisodeRow, Revision
from collector.format.primitives import Primitives, episode_primitives

BATCH = 200   # episodes whose revisions are stored in one commit (one journal fsync)


@dataclass
class Target:
    """One episode to label: its catalog row, the spec to label it with, its action ids (None where the spec's
    actions are continuous vectors), its motion primitives (for named actions: the actions themselves) and what
    else labelling reads of it (its control steps)."""
    row: EpisodeRow
    spec: object
    actions: np.ndarray | None
    primitives: Primitives | None = None
    steps: ControlSteps | None = None


def select_rows(ds: Dataset, episodes=None, task: str | None = None) -> list[EpisodeRow]:
    rows = ds.catalog.episodes(task=task)
    if episodes:
        known = {r.id: r for r in rows}
        missing = [e for e in episodes if e not in known]
        if missing:
            raise UserError(f"{ds.root}: no episode {missing[0]!r}")
        rows = [known[e] for e in episodes]
    return [r for r in rows if r.n_steps > 0]


def load_target(ds: Dataset, row: EpisodeRow, spec_override: str | None = None) -> Target:
    """The episode's actions and primitives and the spec it was recorded with (stored in the file), unless
    overridden: read from its control steps, never its media."""
    steps = ds.control_steps(row)   # no catalog query: safe from worker threads
    spec = load_task(spec_override) if spec_override else steps.spec
    prims = episode_primitives(spec, steps)
    if spec.num_stages != row.num_stages:
        raise UserError(f"spec {spec.name}: {spec.num_stages} stages, but episode {row.id} has {row.num_stages}")
    return Target(row, spec, prims.ids if spec.discrete else None, prims, steps)


def check_specs(ds: Dataset, rows: list[EpisodeRow], check, spec_override: str | None = None):
    """check(spec) on the spec of each of the rows (each distinct one once), before anything is labelled: a spec the
    labeller cannot read stops the run in one line with nothing written. A file that cannot be read is left to the
    run, which reports it."""
    if spec_override:
        check(load_task(spec_override))
        return
    seen = set()
    for row in rows:
        try:
            steps = ds.control_steps(row)
            text = steps.spec_text
            if text in seen:
                continue
            spec = steps.spec
        except EpisodeError:
            continue
        seen.add(text)
        check(spec)


def needs_named_actions(spec, what: str):
    """A SpecError naming the spec's file unless its actions are named (what rules and prompts are written in)."""
    if not spec.discrete:
        names = ", ".join(spec.action_vector.names) if spec.action_vector else ""
        raise SpecError(f"{spec.path}: {what} needs named actions for now: task {spec.name}'s actions are "
                        f"continuous vectors ({names}); label it with 'msbot label changepoint', or by rules over its "
                        "motion primitives ('msbot label primitives' prints them)")


def store(ds: Dataset, episode_id: str, labels, source: str, author: str, info: dict,
          vocabulary: int = 0) -> Revision | None:
    """Append a revision unless the newest one of this source and author already holds the same labels (re-running
    a labeler must not bloat the append-only catalog). A fallback and a real answer are never "the same", nor
    labels in another version of the task's stage vocabulary (0: the spec's stages). Returns the new revision or
    None when unchanged."""
    labels = [int(x) for x in labels]
    for rev in reversed(ds.catalog.revisions(episode_id, source)):
        if rev.author == author:
            if rev.labels == labels and rev.vocabulary == vocabulary and \
                    rev.info.get("fallback", False) == info.get("fallback", False):
                return None
            break
    return ds.catalog.add_revision(episode_id, labels, source, author, info=info, vocabulary=vocabulary)


def label_each(ds: Dataset, rows: list[EpisodeRow], label_one, source: str, summary: dict, on_progress=None) -> dict:
    """Label the rows with label_one(row) -> (labels, author, info) and store the results, BATCH episodes per
    commit (computed first, so the catalog is locked only while storing). An episode whose file cannot be read is
    reported in summary["unreadable"] and the run goes on."""
    summary.setdefault("stored", 0)
    summary.setdefault("unchanged", 0)
    summary.setdefault("unreadable", [])
    for i in range(0, len(rows), BATCH):
        results = []
        for row in rows[i:i + BATCH]:
            try:
                results.append((row, *label_one(row)))
            except EpisodeError as e:
                summary["unreadable"].append({"episode": row.id, "error": str(e)})
        with ds.catalog.batch():
            for row, labels, author, info in results:
                rev = store(ds, row.id, labels, source, author, info)
                summary["stored" if rev else "unchanged"] += 1
        if on_progress:
            for row in rows[i:i + BATCH]:
                on_progress(row)
    return summary
