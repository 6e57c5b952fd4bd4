"""The LLM prompt, built from the task spec and a per-step symbol sequence alone (the paper's appendix): task setup,
the symbols (a discrete spec's named actions, or the motion primitives of a continuous one), the stages, one
labelled example demonstration and the target sequence, optionally run-length compressed.

Two modes. `indices`: the model answers {"boundaries": [...]}, stage boundaries as indices into the written
sequence (runs when compressed, steps when not). `candidates`: change points propose candidate boundaries, each
named by the symbol that starts there ("phi+ #1") and shown with its time and the runs before and after it, and the
model answers {"<stage>": "<candidate>", ...} for each stage after the first. Never a per-step list. `Answer` and
`Choice` say which replies are valid (per boundary the numbers allowed; in candidates mode every candidate tuple in
time order), and each backend constrains decoding with them: a GBNF grammar for llama.cpp in process, a JSON schema
with the bounds (or the candidates' names) for servers and Anthropic, a strict schema for OpenAI. `Prompt.steps`
checks a reply all the same and maps it to step indices.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import cached_property
from itertools import combinations
from math import comb

import numpy as np

from collector.format.stages import boundaries_from_labels

from collector.format.primitives import Primitives

from .runs import encode, format_runs, format_steps, run_starts, run_text

SYSTEM = "You divide robot demonstrations into task stages. You answer with JSON only."
MODES = ("indices", "candidates")
MAX_TUPLES = 1000   # candidates mode lists the valid replies in its JSON schema up to this many
MAX_ENUM = 1000     # indices mode lists each boundary's values in its JSON schema up to this many


class InvalidAnswer(ValueError):
    """A model reply that is not a usable stage division; its message is sent back to the model."""


@dataclass(frozen=True)
class PromptConfig:
    compress: bool = True        # write sequences as [action*num, ...] and ask for run indices
    numbered: bool = False       # prefix every item with its index ("3:hold*4")
    allow_empty_stages: bool = False   # accept boundaries that leave a stage without steps (indices mode)
    mode: str = "indices"        # indices | candidates
    extra_stages: int = 2        # candidates: the cuts into S, S+1, ..., S+extra_stages segments
    context: int = 2             # candidates: runs shown on each side of a candidate


@dataclass(frozen=True)
class Example:
    """The in-context demonstration: its primitives and per-step stage labels, and where they came from."""
    episode_id: str
    symbols: Primitives
    labels: np.ndarray
    source: str

    @property
    def ids(self) -> np.ndarray:
        return self.symbols.ids


def example_usable(example: Example, num_stages: int) -> bool:
    """An example teaches the format only if every stage has steps."""
    b = boundaries_from_labels(example.labels, num_stages)
    return all(x < y for x, y in zip([0] + b, b + [len(example.labels)]))


# ---------------------------------------------------------------- what a valid answer is

@dataclass(frozen=True)
class Answer:
    """Indices mode's valid replies {"boundaries": [b1, ..., bm]}: each b_k within bounds[k], increasing (strictly
    unless `strict` is off)."""
    bounds: tuple[tuple[int, int], ...]
    strict: bool = True

    @property
    def count(self) -> int:
        return len(self.bounds)

    @property
    def schema(self) -> dict:
        """JSON Schema with each boundary's bounds, as minimum/maximum (llama.cpp's server converts them) and, up to
        MAX_ENUM values, as an enum too (llama-cpp-python's converter drops minimum/maximum but holds an enum);
        Anthropic reads it as the tool's input_schema."""
        def item(a, b):
            bound = {"type": "integer", "minimum": a, "maximum": b}
            return {**bound, "enum": list(range(a, b + 1))} if b - a < MAX_ENUM else bound
        arr = {"type": "array", "prefixItems": [item(a, b) for a, b in self.bounds],
               "items": False, "minItems": self.count, "maxItems": self.count}
        return _object({"boundaries": arr})

    @property
    def strict_schema(self) -> dict:
        """The subset OpenAI's strict structured outputs accept: one bound for all items, no length limits (the
        count is checked)."""
        lo, hi = (min(b[0] for b in self.bounds), max(b[1] for b in self.bounds)) if self.bounds else (0, 0)
        return _object({"boundaries": {"type": "array", "items": {"type": "integer", "minimum": lo, "maximum": hi}}})

    @property
    def grammar(self) -> str:
        """GBNF for llama.cpp: exactly `{"boundaries": [b1, b2, ...]}`, each number within its bounds (the order is
        checked afterwards: a grammar of ordered numbers over hundreds of items would be too large)."""
        head, tail = '"{\\"boundaries\\": ["', '"]}"'
        if not self.bounds:
            return f"root ::= {head} {tail}\n"
        lines = [f"root ::= {head} " + ' ", " '.join(f"b{k}" for k in range(self.count)) + f" {tail}"]
        lines += [f"b{k} ::= " + " | ".join(_gbnf(p) for p in int_patterns(a, b)) for k, (a, b) in enumerate(self.bounds)]
        return "\n".join(lines) + "\n"

    def parse(self, text: str | None) -> list[int]:
        """The reply's item indices; InvalidAnswer says what is wrong (JSON, type, count, range, order)."""
        items = parse_answer(text)
        self.check(items)
        return items

    def check(self, items: list[int]) -> None:
        if len(items) != self.count:
            raise InvalidAnswer(f"expected {self.count} boundaries, got {len(items)}")
        lo, hi = (min(b[0] for b in self.bounds), max(b[1] for b in self.bounds)) if self.bounds else (0, 0)
        for b in items:   # the whole range first: the message a model can act on
            if not lo <= b <= hi:
                raise InvalidAnswer(f"boundary {b} is outside {lo}..{hi}")
        if not all(x < y if self.strict else x <= y for x, y in zip(items, items[1:])):
            raise InvalidAnswer(f"boundaries {items} must be {'strictly ' if self.strict else ''}increasing")
        for k, (b, (a, z)) in enumerate(zip(items, self.bounds)):   # implied by the above where strict
            if not a <= b <= z:
                raise InvalidAnswer(f"boundary {b} is outside {a}..{z} (boundary {k + 1} of {self.count})")


@dataclass(frozen=True)
class Choice:
    """Candidates mode's valid replies {"<stage>": "<candidate name>", ...}: for each stage after the first, in
    order, the name of a candidate, the candidates strictly later stage by stage. Every valid reply is spelled out
    in the grammar (and, where they are few, in the schema's enum), so the order is valid by construction too."""
    stages: tuple[str, ...]     # the stages whose start is chosen
    names: tuple[str, ...]      # candidate names, in time order; the reply's numbers are 1-based positions here

    @property
    def count(self) -> int:
        return len(self.stages)

    @property
    def bounds(self) -> tuple[tuple[int, int], ...]:
        return increasing_bounds(1, len(self.names), self.count)

    @cached_property
    def tuples(self) -> list[tuple[int, ...]] | None:
        """Every valid reply as candidate numbers, where there are at most MAX_TUPLES."""
        if comb(len(self.names), self.count) > MAX_TUPLES:
            return None
        return list(combinations(range(1, len(self.names) + 1), self.count))

    def _allowed(self, k: int) -> list[str]:
        lo, hi = self.bounds[k]
        return list(self.names[lo - 1:hi])

    @property
    def schema(self) -> dict:
        """Each stage's candidate names that can start it (an enum of strings); the valid replies themselves as an
        enum of objects where they are few (llama.cpp's server turns that into a grammar of them)."""
        doc = _object({s: {"type": "string", "enum": self._allowed(k)} for k, s in enumerate(self.stages)})
        if self.tuples is not None:
            doc["enum"] = [self.reply(t) for t in self.tuples]
        return doc

    @property
    def strict_schema(self) -> dict:
        return _object({s: {"type": "string", "enum": self._allowed(k)} for k, s in enumerate(self.stages)})

    def reply(self, numbers) -> dict:
        return {s: self.names[c - 1] for s, c in zip(self.stages, numbers)}

    @property
    def grammar(self) -> str:
        """Rule t{j}-{k}: the last j stages, each at a candidate after number k. Every path through the rules is one
        valid reply, written exactly as `{"a": "x #1", "b": "y #2"}`."""
        if not self.stages:
            return 'root ::= "{}"\n'
        m, rules = self.count, {}

        def rule(j: int, above: int) -> str:
            name = f"t{j}-{above}"
            if name not in rules:
                stage = self.stages[m - j]
                lo, hi = self.bounds[m - j]
                alts = []
                for c in range(max(lo, above + 1), hi + 1):
                    pair = _literal(f'"{stage}": "{self.names[c - 1]}"' + (", " if j > 1 else ""))
                    alts.append(pair if j == 1 else f"{pair} {rule(j - 1, c)}")
                rules[name] = " | ".join(alts)
            return name
        start = rule(m, 0)
        return "\n".join([f'root ::= "{{" {start} "}}"'] + [f"{k} ::= {v}" for k, v in rules.items()]) + "\n"

    def parse(self, text: str | None) -> list[int]:
        """The reply's candidate numbers; InvalidAnswer says what is wrong (JSON, a stage missing, an unknown
        candidate, the order)."""
        doc = _json_object(text)
        missing = [s for s in self.stages if s not in doc]
        if missing:
            raise InvalidAnswer(f"the reply names no candidate for {', '.join(missing)}")
        numbers = []
        for s in self.stages:
            if doc[s] not in self.names:
                raise InvalidAnswer(f"{s}: {doc[s]!r} is not one of the target's candidates")
            numbers.append(self.names.index(doc[s]) + 1)
        self.check(numbers)
        return numbers

    def check(self, numbers: list[int]) -> None:
        if len(numbers) != self.count or not all(1 <= c <= len(self.names) for c in numbers):
            raise InvalidAnswer(f"expected {self.count} of the {len(self.names)} candidates")
        if not all(x < y for x, y in zip(numbers, numbers[1:])):
            raise InvalidAnswer(f"the stages must begin at candidates in time order: {', '.join(self.stages)} "
                                f"({', '.join(self.names[c - 1] for c in numbers)})")


@dataclass(frozen=True)
class Schema:
    """A reply described by a JSON schema alone, with no grammar of ours (the stage-names question of
    labeler/propose.py): servers and Anthropic get the schema, llama.cpp in process its own converter's grammar."""
    schema: dict
    grammar = None

    @property
    def strict_schema(self) -> dict:
        return self.schema


def as_answer(answer) -> Answer | Choice | Schema:
    """An Answer, a Choice, or a plain JSON schema (a dict) as a Schema."""
    return Schema(answer) if isinstance(answer, dict) else answer


def _literal(text: str) -> str:
    return json.dumps(text)   # a GBNF string literal escapes as JSON does


def _object(properties: dict) -> dict:
    return {"type": "object", "properties": properties, "required": list(properties), "additionalProperties": False}


def increasing_bounds(lo: int, hi: int, count: int) -> tuple[tuple[int, int], ...]:
    """Per-position bounds of `count` strictly increasing numbers in lo..hi: position k has k numbers below it and
    count-1-k above."""
    return tuple((lo + k, hi - (count - 1 - k)) for k in range(count))


def int_patterns(lo: int, hi: int) -> list[list[str]]:
    """The decimal integers lo..hi (no leading zeros) as a few patterns, each a list of atoms: a digit or a digit
    class "[a-b]" (so a grammar holds a handful of alternatives, not hi-lo+1 literals)."""
    out = []
    for width in range(len(str(max(lo, 0))), len(str(hi)) + 1):
        a, b = max(lo, 10 ** (width - 1) if width > 1 else 0), min(hi, 10 ** width - 1)
        if a <= b:
            out += _same_width(str(a), str(b))
    return out


def _same_width(a: str, b: str) -> list[list[str]]:
    if not a:
        return [[]]
    if a[0] == b[0]:
        return [[a[0]] + rest for rest in _same_width(a[1:], b[1:])]
    k = len(a) - 1
    low_full, high_full = a[1:] == "0" * k, b[1:] == "9" * k
    first, last = int(a[0]) + (not low_full), int(b[0]) - (not high_full)
    out = [] if low_full else [[a[0]] + r for r in _same_width(a[1:], "9" * k)]
    if first <= last:
        out.append([str(first) if first == last else f"[{first}-{last}]"] + ["[0-9]"] * k)
    if not high_full:
        out += [[b[0]] + r for r in _same_width("0" * k, b[1:])]
    return out


def _gbnf(pattern: list[str]) -> str:
    return " ".join(x if x.startswith("[") else f'"{x}"' for x in pattern)


# ---------------------------------------------------------------- the prompt

@dataclass
class Prompt:
    messages: list[dict]
    answer: Answer | Choice
    choices: np.ndarray     # the step each answer number stands for: choices[number - offset]
    offset: int
    n_steps: int
    num_stages: int
    config: PromptConfig
    mode: str               # the mode this prompt asks in (indices where too few candidates were proposed)
    n_items: int            # items of the written target sequence
    candidates: list[int] | None = None   # candidates mode: the candidate boundaries (steps), numbered from 1

    @property
    def schema(self) -> dict:
        return self.answer.schema

    @property
    def text(self) -> str:
        return "\n\n".join(f"### {m['role']}\n{m['content']}" for m in self.messages)

    def steps(self, reply_text: str) -> list[int]:
        """The reply's boundaries as step indices; InvalidAnswer says what is wrong (count, type, order, range)."""
        return [int(self.choices[b - self.offset]) for b in self.answer.parse(reply_text)]

    @property
    def answer_form(self) -> str:
        if self.mode == "candidates":
            return "{" + ", ".join(f'"{s}": ...' for s in self.answer.stages) + "}"
        return '{"boundaries": [...]}'


def _json_object(text: str | None) -> dict:
    if not text or not text.strip():
        raise InvalidAnswer("the reply was empty")
    body = text.strip()
    fenced = re.search(r"\{.*\}", body, re.S)   # tolerate prose or ``` fences around the object
    try:
        doc = json.loads(fenced.group(0) if fenced else body)
    except json.JSONDecodeError as e:
        raise InvalidAnswer(f"the reply is not valid JSON ({e.msg} at character {e.pos})") from None
    if not isinstance(doc, dict):
        raise InvalidAnswer("the reply must be a JSON object")
    return doc


def parse_answer(text: str | None) -> list[int]:
    """The integers of an indices-mode reply {"boundaries": [...]}."""
    doc = _json_object(text)
    if "boundaries" not in doc:
        raise InvalidAnswer('the reply must be a JSON object {"boundaries": [...]}')
    items = doc["boundaries"]
    if not isinstance(items, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in items):
        raise InvalidAnswer('"boundaries" must be a list of integers')
    return items


def _written(ids, names, config: PromptConfig, cuts=()):
    """The sequence as text, its runs (None uncompressed) and the step where each item starts."""
    n = len(ids)
    if config.compress:
        runs = encode(ids, cuts)
        return format_runs(runs, names, config.numbered), runs, run_starts(runs, n)
    return format_steps(ids, names, config.numbered), None, np.arange(n + 1, dtype=np.int64)


def build_prompt(spec, ids, names, descriptions, example: Example, config: PromptConfig = PromptConfig(),
                 candidates=None, example_candidates=None) -> Prompt:
    """The prompt for one target sequence (ids per step; the name and description of each id). Candidates mode
    needs the candidate boundaries (steps) of the target and of the example; with fewer target candidates than
    boundaries it asks for indices instead."""
    ids = np.asarray(ids, dtype=np.int64)
    S = spec.num_stages
    mode = config.mode
    if mode not in MODES:
        raise ValueError(f"prompt mode {mode!r}: expected one of {', '.join(MODES)}")
    if mode == "candidates" and (candidates is None or example_candidates is None):
        raise ValueError("candidates mode needs the candidate boundaries of the target and of the example")
    if mode == "candidates" and len(candidates) < S - 1:
        mode = "indices"
    head = [
        f"Task setup:\n{spec.description.strip()}",
        f"Robot action space (one action per control step, {spec.control_hz:g} steps per second):\n"
        + "\n".join(f"- {n}: {d}" for n, d in zip(names, descriptions)),
        "Stages, in order:\n" + "\n".join(f"{i}. {s}" for i, s in enumerate(spec.stages)),
    ]
    build = _candidates_sections if mode == "candidates" else _indices_sections
    sections, answer, choices, offset, n_items = build(spec, ids, names, example, config, candidates,
                                                       example_candidates)
    messages = [{"role": "system", "content": SYSTEM}, {"role": "user", "content": "\n\n".join(head + sections)}]
    return Prompt(messages, answer, choices, offset, len(ids), S, config, mode, n_items,
                  [int(c) for c in candidates] if mode == "candidates" else None)


def _form(config: PromptConfig) -> str:
    if config.compress:
        form = ("Action sequences are run-length compressed as [action*num, ...]: each item is one action repeated "
                "num times in a row.")
    else:
        form = "Action sequences are written as [action, action, ...]: one item per control step."
    return form + " Items are indexed from 0" + (" and written with their index (index:item)." if config.numbered
                                                 else ".")


def _indices_sections(spec, ids, names, example, config, _candidates, _example_candidates):
    S = spec.num_stages
    later = spec.stages[1:]
    ex_bounds = boundaries_from_labels(example.labels, S)
    ex_text, _, ex_starts = _written(example.ids, example.symbols.names, config, cuts=ex_bounds)
    ex_items = [int(np.searchsorted(ex_starts, b)) for b in ex_bounds]
    text, _, starts = _written(ids, names, config)
    n_items = len(starts) - 1
    if config.allow_empty_stages:
        answer = Answer(tuple((0, n_items) for _ in later), strict=False)
    else:
        answer = Answer(increasing_bounds(1, n_items - 1, S - 1))
    lo, hi = (0, n_items) if config.allow_empty_stages else (1, n_items - 1)
    order = "increasing" if config.allow_empty_stages else "strictly increasing"
    sections = [
        _form(config) + " Every stage is one contiguous stretch of items and the stages follow each other in the order "
        "above. A stage division is given by its boundaries: for each stage after the first, the index of the item "
        "where that stage begins.",
        f"Example demonstration ({len(ex_starts) - 1} items):\n{ex_text}\n"
        f"Its stage division: {json.dumps({'boundaries': ex_items})} ("
        + ", ".join(f"{s} begins at item {b}" for s, b in zip(later, ex_items)) + ").",
        f"Target demonstration ({n_items} items):\n{text}",
        f'Answer with a JSON object {{"boundaries": [...]}} holding {S - 1} {order} item indices between {lo} '
        f"and {hi}: where {', '.join(later)} begin in the target demonstration.",
    ]
    return sections, answer, starts, 0, n_items


def candidate_names(runs, starts, cands, names) -> list[str]:
    """Each candidate named by the symbol that starts there and its count among the candidates starting with that
    symbol: "phi- #1", "hold #2". A stage tends to begin with the same symbol in every demonstration, so the name
    carries over from the example to the target where a step number would not."""
    seen: dict[str, int] = {}
    out = []
    for step in cands:
        sym = names[runs[int(np.searchsorted(starts, step))].symbol]
        seen[sym] = seen.get(sym, 0) + 1
        out.append(f"{sym} #{seen[sym]}")
    return out


def _candidate_lines(runs, starts, cands, labels, names, config, hz, chosen=None) -> str:
    """One line per candidate: its name, step and time, and the runs before and after it."""
    lines = []
    for label, step in zip(labels, cands):
        i = int(np.searchsorted(starts, step))   # the run the candidate starts (candidates are run starts)
        before = ", ".join(run_text(r, names) for r in runs[max(0, i - config.context):i])
        after = ", ".join(run_text(r, names) for r in runs[i:i + config.context])
        where = f"item {i}, step {step}" if config.numbered else f"step {step}"
        mark = f"  <- {chosen[label]} begins here" if chosen and label in chosen else ""
        lines.append(f"- {label}: {where} ({step / hz:.1f} s): {before} | {after}{mark}")
    return "\n".join(lines)


def _candidates_sections(spec, ids, names, example, config, candidates, example_candidates):
    S = spec.num_stages
    later = tuple(spec.stages[1:])
    compressed = PromptConfig(**{**config.__dict__, "compress": True})   # candidates are described by runs
    ex_bounds = boundaries_from_labels(example.labels, S)
    ex_cands = sorted(set(int(c) for c in example_candidates) | set(ex_bounds))   # its division is among them
    ex_names = example.symbols.names
    ex_text, ex_runs, ex_starts = _written(example.ids, ex_names, compressed, cuts=ex_cands)
    ex_labels = candidate_names(ex_runs, ex_starts, ex_cands, ex_names)
    ex_choice = Choice(later, tuple(ex_labels)).reply([ex_cands.index(b) + 1 for b in ex_bounds])
    cands = [int(c) for c in candidates]
    text, runs, starts = _written(ids, names, compressed, cuts=cands)
    labels = candidate_names(runs, starts, cands, names)
    answer = Choice(later, tuple(labels))
    hz = spec.control_hz
    form = "{" + ", ".join(f'"{s}": ...' for s in later) + "}"
    sections = [
        _form(compressed) + " Every stage is one contiguous stretch of steps and the stages follow each other in the "
        "order above. Candidate boundaries are the places where the motion changes. Each is named by the action that "
        'starts there and its count among the candidates starting with that action ("hold #2": the second candidate '
        "where hold starts) and listed with its step, its time and the runs just before and after it "
        "(before | after). A stage division names, for each stage after the first, the candidate where that stage "
        "begins; they follow each other in time.",
        f"Example demonstration ({len(ex_starts) - 1} items):\n{ex_text}\n"
        f"Its candidates:\n"
        + _candidate_lines(ex_runs, ex_starts, ex_cands, ex_labels, ex_names, compressed, hz,
                           {v: k for k, v in ex_choice.items()})
        + f"\nIts stage division: {json.dumps(ex_choice)}",
        f"Target demonstration ({len(starts) - 1} items):\n{text}\n"
        f"Its candidates:\n{_candidate_lines(runs, starts, cands, labels, names, compressed, hz)}",
        f"Answer with a JSON object {form} naming the target's candidates where {', '.join(later)} begin, in time "
        "order.",
    ]
    return sections, answer, np.asarray(cands, dtype=np.int64), 1, len(starts) - 1


def retry_messages(messages: list[dict], reply_text: str | None, error: str,
                   form: str = '{"boundaries": [...]}') -> list[dict]:
    """The conversation extended with the rejected reply and what was wrong with it."""
    return messages + [{"role": "assistant", "content": reply_text or "(no answer)"},
                       {"role": "user", "content": f"That answer is not usable: {error}. Answer again with the JSON "
                                                   f"object {form} only."}]
