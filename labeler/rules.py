"""The rule labeler: stage boundaries from the task spec's rule set (collector.format.stages.rule_boundaries).

Boundary k is the first step of stage k+1: the first (or last) step at or after boundary k-1 whose motion primitive
(collector.format.primitives: a named action, or for an action vector what moves and which way) is one of the
rule's, plus its offset. With `trim_leading_holds = N`, the leading hold steps with index <= N are
dropped before the rules search (the official code's cleanup); they keep stage 0 in the stored labels so that a
revision always has one label per step.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from collector.format.stages import labels_from_boundaries, rule_boundaries

from .store import check_specs, label_each, load_target, select_rows


@dataclass
class RuleResult:
    labels: np.ndarray
    boundaries: list[int]
    missing: list[str] = field(default_factory=list)   # stages whose boundary was not found (put at the end)
    trimmed: int = 0                                     # leading hold steps dropped before the search
    rules: str = ""

    def info(self) -> dict:
        out = {"rules": self.rules, "boundaries": self.boundaries}
        if self.trimmed:
            out["trimmed_leading_holds"] = self.trimmed
            out["trimmed_steps_labelled"] = "stage 0"
        if self.missing:
            out["missing"] = self.missing
        return out


def rule_labels(spec, primitives, rules: str | None = None) -> RuleResult:
    """Rule labels of a primitive sequence (a Primitives, or its ids: for named actions the action ids)."""
    bounds, missing, trimmed = rule_boundaries(spec, primitives, rules)
    n = len(getattr(primitives, "ids", primitives))
    return RuleResult(labels_from_boundaries(bounds, n), bounds, missing, trimmed, spec.rule_set(rules).name)


def check_rules(ds, rows, rules: str | None = None, spec_override: str | None = None):
    """Every spec of the rows has the rule set: else one line (a SpecError), nothing labelled."""
    check_specs(ds, rows, lambda spec: spec.rule_set(rules), spec_override)


def label_dataset(ds, rules: str | None = None, episodes=None, spec_override: str | None = None,
                  on_progress=None) -> dict:
    """Rule-label every episode (or the given ones); store each result as a `rule` revision. Returns a summary."""
    rows = select_rows(ds, episodes)
    check_rules(ds, rows, rules, spec_override)
    summary = {"episodes": len(rows), "missing": []}

    def label_one(row):
        target = load_target(ds, row, spec_override)
        result = rule_labels(target.spec, target.primitives, rules)
        if result.missing:
            summary["missing"].append({"episode": row.id, "stages": result.missing})
        return result.labels, f"rules:{result.rules}", result.info()
    return label_each(ds, rows, label_one, "rule", summary, on_progress)
