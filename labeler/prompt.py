"""The LLM prompt, built from the task spec alone (the paper's appendix): task setup, action space, stages, one
labelled example demonstration and the target action sequence, optionally run-length compressed.

The model answers with stage boundaries as indices into the written sequence (runs when compressed, steps when
not), never with a per-step list; `Prompt.steps` checks such an answer and maps it to step indices.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass

import numpy as np

from collector.format.stages import boundaries_from_labels

from .runs import encode, format_runs, format_steps, run_starts

SYSTEM = "You divide robot demonstrations into task stages. You answer with JSON only."


class InvalidAnswer(ValueError):
    """A model reply that is not a usable stage division; its message is sent back to the model."""


@dataclass(frozen=True)
class PromptConfig:
    compress: bool = True        # write sequences as [action*num, ...] and ask for run indices
    numbered: bool = False       # prefix every item with its index ("3:hold*4")
    allow_empty_stages: bool = False   # accept boundaries that leave a stage without steps


@dataclass(frozen=True)
class Example:
    """The in-context demonstration: its actions and per-step stage labels, and where they came from."""
    episode_id: str
    actions: np.ndarray
    labels: np.ndarray
    source: str


def example_usable(example: Example, num_stages: int) -> bool:
    """An example teaches the format only if every stage has steps."""
    b = boundaries_from_labels(example.labels, num_stages)
    return all(x < y for x, y in zip([0] + b, b + [len(example.labels)]))


@dataclass
class Prompt:
    messages: list[dict]
    schema: dict
    starts: np.ndarray      # step index where each written item starts, plus n_steps
    n_steps: int
    num_stages: int
    config: PromptConfig

    @property
    def n_items(self) -> int:
        return len(self.starts) - 1

    @property
    def text(self) -> str:
        return "\n\n".join(f"### {m['role']}\n{m['content']}" for m in self.messages)

    def steps(self, reply_text: str) -> list[int]:
        """The reply's boundaries as step indices; InvalidAnswer says what is wrong (count, type, order, range)."""
        items = parse_answer(reply_text)
        want = self.num_stages - 1
        if len(items) != want:
            raise InvalidAnswer(f"expected {want} boundaries, got {len(items)}")
        lo, hi = (0, self.n_items) if self.config.allow_empty_stages else (1, self.n_items - 1)
        for b in items:
            if not lo <= b <= hi:
                raise InvalidAnswer(f"boundary {b} is outside {lo}..{hi} (the target has {self.n_items} items, "
                                    "indexed from 0)")
        ordered = all(x <= y if self.config.allow_empty_stages else x < y for x, y in zip(items, items[1:]))
        if not ordered:
            raise InvalidAnswer(f"boundaries {items} must be {'' if self.config.allow_empty_stages else 'strictly '}"
                                "increasing")
        return [int(self.starts[b]) for b in items]


def parse_answer(text: str | None) -> list[int]:
    if not text or not text.strip():
        raise InvalidAnswer("the reply was empty")
    body = text.strip()
    fenced = re.search(r"\{.*\}", body, re.S)   # tolerate prose or ``` fences around the object
    try:
        doc = json.loads(fenced.group(0) if fenced else body)
    except json.JSONDecodeError as e:
        raise InvalidAnswer(f"the reply is not valid JSON ({e.msg} at character {e.pos})") from None
    if not isinstance(doc, dict) or "boundaries" not in doc:
        raise InvalidAnswer('the reply must be a JSON object {"boundaries": [...]}')
    items = doc["boundaries"]
    if not isinstance(items, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in items):
        raise InvalidAnswer('"boundaries" must be a list of integers')
    return items


def answer_schema(num_boundaries: int) -> dict:
    return {"type": "object",
            "properties": {"boundaries": {"type": "array", "items": {"type": "integer"},
                                          "minItems": num_boundaries, "maxItems": num_boundaries}},
            "required": ["boundaries"], "additionalProperties": False}


def _written(actions, spec, config: PromptConfig, cuts=()):
    """The sequence as text and the step where each item starts."""
    n = len(actions)
    if config.compress:
        runs = encode(actions, cuts)
        return format_runs(runs, spec, config.numbered), run_starts(runs, n)
    return format_steps(actions, spec, config.numbered), np.arange(n + 1, dtype=np.int64)


def build_prompt(spec, actions, example: Example, config: PromptConfig = PromptConfig()) -> Prompt:
    actions = np.asarray(actions, dtype=np.int64)
    S = spec.num_stages
    ex_bounds = boundaries_from_labels(example.labels, S)
    ex_text, ex_starts = _written(example.actions, spec, config, cuts=ex_bounds)
    ex_items = [int(np.searchsorted(ex_starts, b)) for b in ex_bounds]
    text, starts = _written(actions, spec, config)
    n_items = len(starts) - 1
    later = spec.stages[1:]

    if config.compress:
        form = ("Action sequences are run-length compressed as [action*num, ...]: each item is one action repeated "
                "num times in a row.")
    else:
        form = "Action sequences are written as [action, action, ...]: one item per control step."
    form += " Items are indexed from 0" + (" and written with their index (index:item)." if config.numbered else ".")
    order = "increasing" if config.allow_empty_stages else "strictly increasing"
    lo, hi = ("0", f"{n_items}") if config.allow_empty_stages else ("1", f"{n_items - 1}")
    user = "\n\n".join([
        f"Task setup:\n{spec.description}",
        f"Robot action space (one action per control step, {spec.control_hz:g} steps per second):\n"
        + "\n".join(f"- {a.name}: {a.description or ('hold still' if a.is_hold else a.name)}" for a in spec.actions),
        "Stages, in order:\n" + "\n".join(f"{i}. {s}" for i, s in enumerate(spec.stages)),
        form + " Every stage is one contiguous stretch of items and the stages follow each other in the order above. "
        "A stage division is given by its boundaries: for each stage after the first, the index of the item where "
        "that stage begins.",
        f"Example demonstration ({len(ex_starts) - 1} items):\n{ex_text}\n"
        f"Its stage division: {json.dumps({'boundaries': ex_items})} ("
        + ", ".join(f"{s} begins at item {b}" for s, b in zip(later, ex_items)) + ").",
        f"Target demonstration ({n_items} items):\n{text}",
        f'Answer with a JSON object {{"boundaries": [...]}} holding {S - 1} {order} item indices between {lo} '
        f"and {hi}: where {', '.join(later)} begin in the target demonstration.",
    ])
    messages = [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user}]
    return Prompt(messages, answer_schema(S - 1), starts, len(actions), S, config)


def retry_messages(messages: list[dict], reply_text: str | None, error: str) -> list[dict]:
    """The conversation extended with the rejected reply and what was wrong with it."""
    return messages + [{"role": "assistant", "content": reply_text or "(no answer)"},
                       {"role": "user", "content": f"That answer is not usable: {error}. Answer again with the JSON "
                                                   'object {"boundaries": [...]} only.'}]
