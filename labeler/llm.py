"""The LLM labeler: prompt, ask, check, ask again with the error, or fall back to the rules (flagged).

Two modes (PromptConfig.mode): `indices`, the model points at run (or step) indices; `candidates`, change points
propose candidate boundaries (labeler/candidates.py) and the model picks the one where each stage begins. Backends
constrain decoding to valid replies (prompt.Answer), so a reply out of range cannot be produced where the backend
honours the constraint; every reply is still checked.

An invalid labelling is never stored: every stored `llm` revision is either a checked answer expanded to steps or
the rule labels with info {"fallback": true, "errors": [...]}. Replies are cached by prompt hash inside the dataset
(labels/llm-cache/<sha256>.json), so a re-run costs nothing; token usage and cost go into each revision's info.
"""
from __future__ import annotations

import hashlib
import json
import threading
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from collector import Episode, SpecError, UserError
from collector.format.atomic import write_text
from collector.format.primitives import episode_primitives
from collector.format.stages import labels_from_boundaries

from .backends import BackendConfig, BackendError, ModelCrashed, Reply, make_backend, price_of
from .candidates import propose
from .prompt import (
    Example,
    InvalidAnswer,
    Prompt,
    PromptConfig,
    as_answer,
    build_prompt,
    example_usable,
    retry_messages,
)
from .rules import rule_labels
from .store import Target, load_target, select_rows, store

CACHE_DIR = "labels/llm-cache"


@dataclass(frozen=True)
class LLMConfig:
    prompt: PromptConfig = field(default_factory=PromptConfig)
    retries: int = 2                   # further attempts after the first, each told what was wrong
    jobs: int = 4                      # episodes in flight at once
    use_cache: bool = True
    rules: str | None = None           # the rule set to fall back to (default: the spec's)
    price: tuple[float, float] | None = None   # USD per million input/output tokens (default: PRICES table)


class ReplyCache:
    """Replies by the hash of everything that determines them (backend, model, messages, schema)."""

    def __init__(self, root: Path | None):
        self.root = root
        self._lock = threading.Lock()

    @staticmethod
    def key(backend_name: str, messages: list[dict], answer, max_tokens: int) -> str:
        answer = as_answer(answer)
        doc = {"backend": backend_name, "messages": messages, "schema": answer.schema, "max_tokens": max_tokens}
        if answer.grammar is not None:
            doc["grammar"] = answer.grammar
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    def get(self, key: str) -> Reply | None:
        if self.root is None:
            return None
        try:
            return Reply(**json.loads((self.root / f"{key}.json").read_text()))
        except (OSError, ValueError, TypeError):
            return None   # absent or torn: ask again

    def put(self, key: str, reply: Reply):
        if self.root is not None:
            with self._lock:
                write_text(self.root / f"{key}.json", json.dumps(asdict(reply)))


@dataclass
class Outcome:
    labels: np.ndarray
    info: dict

    @property
    def fallback(self) -> bool:
        return bool(self.info.get("fallback"))


def ask(prompt: Prompt, backend, cache: ReplyCache, retries: int) -> tuple[list[int] | None, dict]:
    """Ask until an answer checks out or the attempts are spent. Returns (step boundaries or None, record)."""
    messages, errors = prompt.messages, []
    # tokens of every reply used, and those of the calls made now (what this run is billed for)
    usage = {"prompt_tokens": 0, "completion_tokens": 0, "calls": 0, "cached_calls": 0,
             "billed_prompt_tokens": 0, "billed_completion_tokens": 0}
    first_key = None
    for attempt in range(1 + max(0, retries)):
        key = cache.key(backend.name, messages, prompt.answer, backend.cfg.max_tokens)
        first_key = first_key or key
        reply = cache.get(key)
        if reply is None:
            try:
                reply = backend.complete(messages, prompt.answer)
            except ModelCrashed as e:   # asking again would crash again: this episode falls back to the rules
                errors.append(f"attempt {attempt + 1}: {e}")
                return None, {"attempts": attempt + 1, "errors": errors, "usage": usage, "prompt_sha256": first_key,
                              "crashed": str(e)}
            except BackendError as e:
                errors.append(f"attempt {attempt + 1}: {e}")
                continue   # same messages again: nothing was said that could be corrected
            cache.put(key, reply)
            usage["calls"] += 1
            usage["billed_prompt_tokens"] += reply.prompt_tokens
            usage["billed_completion_tokens"] += reply.completion_tokens
        else:
            usage["cached_calls"] += 1
        usage["prompt_tokens"] += reply.prompt_tokens
        usage["completion_tokens"] += reply.completion_tokens
        try:
            if reply.refusal or not reply.text:
                raise InvalidAnswer(f"the model gave no answer ({(reply.refusal or 'empty reply')[:120]})")
            steps = prompt.steps(reply.text)
            return steps, {"attempts": attempt + 1, "errors": errors, "usage": usage, "prompt_sha256": first_key,
                           "answer": prompt.answer.parse(reply.text)}
        except InvalidAnswer as e:
            errors.append(f"attempt {attempt + 1}: {e}")
            messages = retry_messages(messages, reply.text, str(e), prompt.answer_form)
    return None, {"attempts": 1 + max(0, retries), "errors": errors, "usage": usage, "prompt_sha256": first_key}


def make_prompt(target: Target, example: Example, config: PromptConfig) -> Prompt:
    """The prompt for a target; in candidates mode with the change points' candidates of it and of the example."""
    sym = target.primitives
    cands = ex_cands = None
    if config.mode == "candidates":
        if not target.spec.discrete:
            raise UserError(f"{target.spec.path}: candidates mode needs named actions for now (the change points "
                            "it proposes from cut named actions); use --mode indices")
        cands = propose(target.spec, sym.ids, config.extra_stages)
        ex_cands = propose(target.spec, example.ids, config.extra_stages)
    return build_prompt(target.spec, sym.ids, sym.names, sym.descriptions, example, config, cands, ex_cands)


def label_target(target: Target, example: Example, backend, cfg: LLMConfig, cache: ReplyCache) -> Outcome:
    spec = target.spec
    prompt = make_prompt(target, example, cfg.prompt)
    n = prompt.n_steps
    steps, record = ask(prompt, backend, cache, cfg.retries)
    if cfg.price:
        price = cfg.price
    elif backend.name.startswith("local:"):
        price = (0.0, 0.0)   # runs here: no bill
    else:
        price = price_of(backend.model)
    u = record["usage"]
    cost = (u["billed_prompt_tokens"] * price[0] + u["billed_completion_tokens"] * price[1]) / 1e6 if price else 0.0
    info = {"backend": backend.name, "mode": prompt.mode, "compressed": cfg.prompt.compress,
            "numbered": cfg.prompt.numbered, "items": prompt.n_items,
            "example": {"episode": example.episode_id, "source": example.source},
            **record, "cost_usd": round(cost, 6), "price_known": price is not None, "fallback": steps is None}
    if prompt.mode == "candidates":   # what was proposed (steps and names), and which were chosen (numbered from 1)
        info["candidates"] = prompt.candidates
        info["candidate_names"] = list(prompt.answer.names)
        info["choice"] = record.get("answer")
    if steps is None:
        labels, how = fallback_labels(target, cfg.rules)
        info.update(how)
        return Outcome(labels, info)
    info["boundaries"] = steps
    return Outcome(labels_from_boundaries(steps, n), info)


def check_spec(spec, mode: str):
    """One line before a model loads where the spec cannot be labelled in this mode."""
    if mode == "candidates" and not spec.discrete:
        raise SpecError(f"{spec.path}: candidates mode needs named actions for now (the change points it proposes "
                        f"cut named actions); task {spec.name} has continuous vectors: use --mode indices")


def fallback_labels(target: Target, rules: str | None = None) -> tuple[np.ndarray, dict]:
    """What stands in for an answer that never checked out: the spec's rules (over its primitives), or change points
    where the spec has no rules (an imported task). Returns the labels and what the revision's info says of them."""
    if target.spec.rules:
        fb = rule_labels(target.spec, target.primitives, rules)
        return fb.labels, {"fallback_rules": fb.rules, "boundaries": fb.boundaries}
    from .changepoint import changepoint_labels
    labels, cp = changepoint_labels(target.steps, target.spec, target.actions)
    return labels, {"fallback_changepoint": cp["method"], "boundaries": cp["boundaries"]}


# ---------------------------------------------------------------- in-context examples

def example_from_episode(ds, row, rules: str | None = None) -> Example:
    """An episode as an example: its newest human labels, else its newest rule labels, else rules computed now."""
    target = load_target(ds, row)
    sym = target.primitives
    for source in ("human", "rule"):
        rev = ds.catalog.newest(row.id, source)
        labels = ds.catalog.labels_in(rev, 0) if rev is not None else None   # in the spec's stages, or none
        if labels is not None:
            return Example(row.id, sym, np.asarray(labels), source)
    labels, how = fallback_labels(target, rules)
    made = f"rules:{how['fallback_rules']}" if "fallback_rules" in how else "changepoint"
    return Example(row.id, sym, labels, f"{made} (computed)")


def example_from_file(path, rules: str | None = None) -> Example:
    with Episode(path) as ep:
        spec, eid = ep.spec, ep.meta.get("episode_id") or Path(path).stem
        prims = episode_primitives(spec, ep)
    r = rule_labels(spec, prims.ids, rules)
    return Example(eid, prims, r.labels, f"rules:{r.rules} (computed)")


class ExamplePicker:
    """The in-context example for each target: a labelled episode of the same task that is not the target (human
    labels preferred over rule labels), or the one the user named."""

    def __init__(self, ds, chosen: str | None = None, rules: str | None = None):
        self.ds, self.rules, self._cache = ds, rules, {}
        self.chosen = None
        if chosen:
            self.chosen = example_from_file(chosen, rules) if chosen.endswith(".mcap") else \
                example_from_episode(ds, ds.catalog.episode(chosen), rules)

    def _ranked(self, task: str) -> list:
        if task not in self._cache:
            rows = [r for r in self.ds.catalog.episodes(task=task) if r.n_steps > 0 and r.status != "rejected"]
            rank = {"human": 0, "rule": 1}
            def score(r):
                have = self.ds.catalog.sources(r.id)
                return min((rank[s] for s in have if s in rank), default=2)
            self._cache[task] = [[r, None] for r in sorted(rows, key=score)]
        return self._cache[task]

    def __call__(self, target: Target) -> Example:
        if self.chosen is not None:
            if self.chosen.episode_id == target.row.id:
                raise UserError(f"--example {self.chosen.episode_id}: the example cannot be the episode to label")
            return self.chosen
        for item in self._ranked(target.row.task):
            row, ex = item
            if row.id == target.row.id:
                continue
            if ex is None:
                ex = item[1] = example_from_episode(self.ds, row, self.rules)
            if len(ex.labels) == len(ex.ids) and example_usable(ex, target.spec.num_stages):
                return ex
        raise UserError(f"{self.ds.root}: no other {target.row.task} episode with usable labels to show the model "
                        "as an example; record or label another one, or pass --example EPISODE.mcap")


# ---------------------------------------------------------------- the dataset run

def label_dataset(ds, backend_cfg: BackendConfig, cfg: LLMConfig = LLMConfig(), episodes=None,
                  example: str | None = None, backend=None, on_progress=None) -> dict:
    """LLM-label the episodes, `cfg.jobs` at a time; store each outcome (answer or flagged fallback) as it lands."""
    backend = backend or make_backend(backend_cfg)
    rows = select_rows(ds, episodes)
    picker = ExamplePicker(ds, example, cfg.rules)
    targets = [load_target(ds, r) for r in rows]
    for t in targets:
        check_spec(t.spec, cfg.prompt.mode)
    jobs = [(t, picker(t)) for t in targets]   # examples are picked here, in this thread (catalog reads)
    cache = ReplyCache(ds.root / CACHE_DIR if cfg.use_cache else None)
    summary = {"episodes": len(jobs), "stored": 0, "unchanged": 0, "fallback": [], "prompt_tokens": 0,
               "completion_tokens": 0, "calls": 0, "cached_calls": 0, "cost_usd": 0.0}
    author = f"llm:{backend.name}"
    with ThreadPoolExecutor(max(1, cfg.jobs)) as pool:
        futures = {pool.submit(label_target, t, ex, backend, cfg, cache): t for t, ex in jobs}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)   # stored as each lands
            for f in sorted(done, key=lambda f: f.exception() is not None):   # store finished work first
                if f.exception() is not None:
                    for p in pending:
                        p.cancel()
                    raise f.exception()
                target, out = futures[f], f.result()
                rev = store(ds, target.row.id, out.labels, "llm", author, out.info)
                summary["stored" if rev else "unchanged"] += 1
                if out.fallback:
                    summary["fallback"].append({"episode": target.row.id, "errors": out.info["errors"],
                                                "crashed": out.info.get("crashed")})
                for k in ("prompt_tokens", "completion_tokens", "calls", "cached_calls"):
                    summary[k] += out.info["usage"][k]
                summary["cost_usd"] += out.info["cost_usd"]
                if on_progress:
                    on_progress(target.row, out)
    return summary
