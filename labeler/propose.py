"""Stage names and boundaries proposed by an LLM for a dataset that has neither (an import whose spec has placeholder
stages), with no labelled example: `msbot stages propose DATASET`.

Two questions, each answered as JSON through the backends' structured output (labeler/backends.py), every reply
cached by prompt hash as the labeller's are (labels/llm-cache):
1. The vocabulary. From the task's text (the spec's description and the source's own task strings, such as a LeRobot
   import's) and the motion of a few episodes written as runs of motion primitives, the model names the stages every
   demonstration goes through, in order: 2 to 8 short names (or as many as --stages says).
2. The boundaries. For each episode, given those names and the episode's primitive runs, where each stage after the
   first begins (item indices, checked as the labeller's answers are: labeler/prompt.Prompt).
An answer that fails its check goes back to the model with the error. Stage names that never check out stop the
run (nothing is written); an episode whose boundaries never check out is cut by change points into the proposed
stages (labeler/changepoint.py), flagged as a fallback.

The names become a new version of the task's stage vocabulary (collector/format/stage_vocabulary.py, change
"propose"), and the boundaries `llm` revisions written under it, all in one catalog commit; every earlier revision
keeps its own stages. Proposing the current names again adds no version.

The motion is each episode's primitives (collector/format/primitives.py: a discrete spec's named actions, or for an
action vector `still`, `gripper close`, `arm shoulder_lift+`, ...) as runs, `[primitive*steps, ...]`.
"""
from __future__ import annotations

import json
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from collector import Episode, UserError
from collector.format.stage_vocabulary import check_names
from collector.format.stages import labels_from_boundaries

from .backends import BackendConfig, BackendError, ModelCrashed, make_backend
from .llm import CACHE_DIR, ReplyCache, ask
from .prompt import Answer, InvalidAnswer, Prompt, PromptConfig, increasing_bounds
from .store import load_target, select_rows, store

SYSTEM = "You name the stages of robot demonstrations and find where they begin. You answer with JSON only."
MIN_STAGES, MAX_STAGES = 2, 8
NAME_CHARS = 24           # the longest stage name asked for
SHOWN_ITEMS = 80          # primitive runs of one demonstration in the vocabulary question (the rest elided)


@dataclass(frozen=True)
class ProposeConfig:
    stages: int | None = None          # exactly this many stages (default: the model says, 2..8)
    names: tuple[str, ...] = ()        # skip the vocabulary question: these stages
    show: int = 3                      # demonstrations shown in the vocabulary question
    retries: int = 2
    jobs: int = 1
    use_cache: bool = True
    dry_run: bool = False              # propose and report; write nothing


@dataclass
class Motion:
    """An episode's motion as runs of primitives: the run names, their lengths and first steps, and what each
    primitive means."""
    names: list[str]
    counts: list[int]
    starts: np.ndarray        # first step of each run, then n_steps
    glossary: dict[str, str]

    @property
    def n_steps(self) -> int:
        return int(self.starts[-1])

    def text(self, numbered: bool = False, limit: int | None = None) -> str:
        items = [f"{name}*{c}" for name, c in zip(self.names, self.counts)]
        if numbered:
            items = [f"{k}:{x}" for k, x in enumerate(items)]
        if limit is not None and len(items) > limit:
            items = items[:limit] + [f"... ({len(self.names) - limit} more runs)"]
        return "[" + ", ".join(items) + "]"


def motion_of(target) -> Motion:
    """The episode's motion primitives (collector/format/primitives.py) as runs, with what each one means."""
    p = target.primitives
    runs = p.runs()
    used = dict.fromkeys(np.asarray(p.ids, np.int64).tolist())
    return Motion([name for name, _, _ in runs], [k for _, _, k in runs],
                  np.array([s for _, s, _ in runs] + [len(p)], np.int64),
                  {p.names[i]: p.descriptions[i] for i in used})


# ---------------------------------------------------------------- the questions

def task_text(spec, metas) -> str:
    """The spec's description and the source's own task strings (an import's `lerobot_task`, ...)."""
    said = []
    for meta in metas:
        for key, value in meta.items():
            if key.endswith("_task") and key != "task" and isinstance(value, str) and value.strip():
                said.append(value.strip())
    text = spec.description.strip() if spec.description and "(no description" not in spec.description else ""
    strings = list(dict.fromkeys(said))[:5]
    if strings:
        text += ("\n" if text else "") + "The dataset describes its demonstrations as: " + \
            "; ".join(f'"{s}"' for s in strings)
    return text or f"(the task {spec.name} has no description)"


def robot_text(spec) -> str:
    if spec.discrete:
        return ("The robot takes one named action per control step: "
                + ", ".join(f"{a.name} ({a.description or ('hold still' if a.is_hold else a.name)})"
                            for a in spec.actions) + ".")
    vec = spec.action_vector
    return (f"The robot commands a vector of {vec.size} values per control step ({vec.mode}): "
            f"{', '.join(vec.names)}" + (f"; {vec.gripper} is the gripper's opening" if vec.gripper else "") + ".")


def glossary_text(motions) -> str:
    seen = {}
    for m in motions:
        for name, what in m.glossary.items():
            seen.setdefault(name, what)
    return "\n".join(f"- {k}: {v}" for k, v in seen.items())


def stages_schema(count: int | None) -> dict:
    lo, hi = (count, count) if count else (MIN_STAGES, MAX_STAGES)
    return {"type": "object",
            "properties": {"stages": {"type": "array", "minItems": lo, "maxItems": hi,
                                      "items": {"type": "string", "minLength": 1, "maxLength": NAME_CHARS}}},
            "required": ["stages"], "additionalProperties": False}


def parse_stages(text: str | None, count: int | None) -> tuple[str, ...]:
    """The reply's stage names, normalised to lower_case_words; InvalidAnswer says what is wrong."""
    if not text or not text.strip():
        raise InvalidAnswer("the reply was empty")
    body = re.search(r"\{.*\}", text, re.S)
    try:
        doc = json.loads(body.group(0) if body else text)
    except json.JSONDecodeError as e:
        raise InvalidAnswer(f"the reply is not valid JSON ({e.msg} at character {e.pos})") from None
    items = doc.get("stages") if isinstance(doc, dict) else None
    if not isinstance(items, list) or not all(isinstance(x, str) for x in items):
        raise InvalidAnswer('the reply must be a JSON object {"stages": ["name", ...]} of strings')
    names = tuple(re.sub(r"[^a-z0-9]+", "_", x.lower()).strip("_")[:NAME_CHARS].strip("_") for x in items)
    lo, hi = (count, count) if count else (MIN_STAGES, MAX_STAGES)
    if not lo <= len(names) <= hi:
        raise InvalidAnswer(f"expected {lo if lo == hi else f'{lo} to {hi}'} stages, got {len(names)}")
    if any(not x for x in names):
        raise InvalidAnswer("a stage name is empty (use letters)")
    dup = next((x for x in names if names.count(x) > 1), None)
    if dup is not None:
        raise InvalidAnswer(f"stage {dup!r} is named twice: every stage needs a name of its own")
    try:
        return check_names(names)
    except UserError as e:
        raise InvalidAnswer(str(e)) from None


def vocabulary_messages(spec, text: str, motions: list[Motion], count: int | None) -> list[dict]:
    how_many = f"exactly {count}" if count else f"between {MIN_STAGES} and {MAX_STAGES}"
    demos = "\n".join(f"Demonstration {k + 1} ({m.n_steps} steps, {len(m.names)} runs):\n{m.text(limit=SHOWN_ITEMS)}"
                      for k, m in enumerate(motions))
    user = "\n\n".join([
        f"Task:\n{text}",
        robot_text(spec),
        "Motion primitives (what the robot does over a stretch of steps):\n" + glossary_text(motions),
        f"Demonstrations, each as its primitives run-length compressed as [primitive*steps, ...] "
        f"({spec.control_hz:g} steps per second):\n{demos}",
        f"Every demonstration goes through the same {how_many} stages of the task, in the same order; a stage is "
        "what the robot is doing towards the task's goal (reaching, grasping, lifting, placing, ...), usually "
        "several primitives long.",
        'Answer with a JSON object {"stages": [...]} naming the stages in the order they happen, each in one to '
        "three lower-case words.",
    ])
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user}]


def boundary_prompt(spec, text: str, motion: Motion, names) -> Prompt:
    n_items = len(motion.names)
    S = len(names)
    user = "\n\n".join([
        f"Task:\n{text}",
        "Motion primitives:\n" + glossary_text([motion]),
        "Stages, in order:\n" + "\n".join(f"{i}. {s}" for i, s in enumerate(names)),
        f"Target demonstration ({motion.n_steps} steps, {spec.control_hz:g} per second) as {n_items} runs of "
        "primitives, each written index:primitive*steps:\n" + motion.text(numbered=True),
        "Every stage is one contiguous stretch of runs and the stages follow each other in the order above. "
        f'Answer with a JSON object {{"boundaries": [...]}} holding {S - 1} strictly increasing run indices '
        f"between 1 and {n_items - 1}: the run where {', '.join(names[1:])} begin.",
    ])
    messages = [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user}]
    answer = Answer(increasing_bounds(1, n_items - 1, S - 1))   # each run index within its bounds
    return Prompt(messages, answer, motion.starts, 0, motion.n_steps, S, PromptConfig(numbered=True), "indices",
                  n_items)


def ask_stages(messages, count, backend, cache: ReplyCache, retries: int) -> tuple[tuple[str, ...] | None, dict]:
    """Ask for the stage names until they check out or the attempts are spent: (names or None, record)."""
    schema = stages_schema(count)
    errors, usage = [], {"prompt_tokens": 0, "completion_tokens": 0, "calls": 0, "cached_calls": 0}
    for attempt in range(1 + max(0, retries)):
        key = cache.key(backend.name, messages, schema, backend.cfg.max_tokens)
        reply = cache.get(key)
        if reply is None:
            try:
                reply = backend.complete(messages, schema)
            except ModelCrashed as e:
                errors.append(f"attempt {attempt + 1}: {e}")
                break
            except BackendError as e:
                errors.append(f"attempt {attempt + 1}: {e}")
                continue
            cache.put(key, reply)
            usage["calls"] += 1
        else:
            usage["cached_calls"] += 1
        usage["prompt_tokens"] += reply.prompt_tokens
        usage["completion_tokens"] += reply.completion_tokens
        try:
            if reply.refusal:
                raise InvalidAnswer(f"the model gave no answer ({reply.refusal[:120]})")
            return parse_stages(reply.text, count), {"attempts": attempt + 1, "errors": errors, "usage": usage,
                                                     "prompt_sha256": key}
        except InvalidAnswer as e:
            errors.append(f"attempt {attempt + 1}: {e}")
            messages = messages + [{"role": "assistant", "content": reply.text or "(no answer)"},
                                   {"role": "user", "content": f"That answer is not usable: {e}. Answer again with "
                                                               'the JSON object {"stages": [...]} only.'}]
    return None, {"attempts": len(errors), "errors": errors, "usage": usage}


# ---------------------------------------------------------------- the dataset run

def _spread(items: list, k: int) -> list:
    """k items spread evenly over the list (first and last included)."""
    if len(items) <= k:
        return list(items)
    return [items[round(i * (len(items) - 1) / (k - 1))] for i in range(k)] if k > 1 else items[:1]


def propose(ds, task: str, backend_cfg: BackendConfig, cfg: ProposeConfig = ProposeConfig(), episodes=None,
            backend=None, on_progress=None) -> dict:
    """Propose the task's stages and each episode's boundaries; store them (unless cfg.dry_run). Returns a summary:
    names, version, per-episode boundaries (steps), fallbacks, token counts."""
    rows = [r for r in select_rows(ds, episodes, task=task) if r.status != "rejected"]
    if not rows:
        raise UserError(f"{ds.root}: no episode of task {task} with control steps to propose stages for")
    count = cfg.stages if not cfg.names else len(cfg.names)
    if count is not None and not MIN_STAGES <= count <= MAX_STAGES:
        raise UserError(f"--stages {count}: between {MIN_STAGES} and {MAX_STAGES}")
    targets, motions, metas = [], [], []
    for row in rows:
        target = load_target(ds, row)
        with Episode(ds.path_of(row)) as ep:
            metas.append(ep.meta)
        motions.append(motion_of(target))
        targets.append(target)
    spec = targets[0].spec
    text = task_text(spec, metas)
    backend = backend or make_backend(backend_cfg)
    cache = ReplyCache(ds.root / CACHE_DIR if cfg.use_cache else None)
    summary = {"task": task, "backend": backend.name, "episodes": len(rows), "fallback": [], "calls": 0,
               "cached_calls": 0, "prompt_tokens": 0, "completion_tokens": 0}

    def count_usage(u):
        for k in ("calls", "cached_calls", "prompt_tokens", "completion_tokens"):
            summary[k] += u.get(k, 0)

    if cfg.names:
        names = check_names(tuple(cfg.names), "--names")
        summary["vocabulary"] = {"given": True}
    else:
        shown = _spread(list(range(len(rows))), max(1, cfg.show))
        messages = vocabulary_messages(spec, text, [motions[i] for i in shown], count)
        names, record = ask_stages(messages, count, backend, cache, cfg.retries)
        count_usage(record["usage"])
        if names is None:
            raise UserError(f"{backend.name} gave no usable stage names in {record['attempts']} attempts "
                            f"({'; '.join(record['errors'])[:300]}); nothing was written; name them yourself with "
                            "--names a,b,c")
        summary["vocabulary"] = {**record, "shown": [rows[i].id for i in shown]}
    summary["stages"] = list(names)

    def boundaries(i: int):
        m, target = motions[i], targets[i]
        if len(m.names) >= len(names):
            steps, record = ask(boundary_prompt(spec, text, m, names), backend, cache, cfg.retries)
        else:
            steps, record = None, {"errors": [f"{len(m.names)} runs of primitives for {len(names)} stages"],
                                   "usage": {}}
        info = {"method": "stage vocabulary proposal", "backend": backend.name, "stages": list(names),
                "runs": len(m.names), **{k: v for k, v in record.items() if k != "answer"}, "fallback": steps is None}
        if steps is None:
            from .changepoint import changepoint_labels
            labels, cp = changepoint_labels(target.steps, replace(target.spec, stages=tuple(names)), target.actions)
            info.update(fallback_method="changepoint", boundaries=cp["boundaries"])
        else:
            labels = labels_from_boundaries(steps, m.n_steps)
            info["boundaries"] = steps
        return target.row, labels, info

    results = []
    with ThreadPoolExecutor(max(1, cfg.jobs)) as pool:
        for row, labels, info in pool.map(boundaries, range(len(rows))):
            results.append((row, labels, info))
            count_usage(info.get("usage") or {})
            if info["fallback"]:
                summary["fallback"].append({"episode": row.id, "errors": info.get("errors", [])})
            if on_progress:
                on_progress(row)
    summary["boundaries"] = {row.id: info["boundaries"] for row, _, info in results}
    if cfg.dry_run:
        summary.update(version=None, stored=0, unchanged=0)
        return summary
    author = f"llm:{backend.name}"
    stored = 0
    with ds.catalog.batch():   # the names and every episode's labels in one commit: all of them, or none
        now = ds.stage_vocabulary(task)
        version = now.version if now.stages == names else ds.propose_stages(
            task, names, author, {"backend": backend.name, "episodes": len(rows),
                                  "shown": summary["vocabulary"].get("shown", [])}).version
        for row, labels, info in results:
            stored += store(ds, row.id, labels, "llm", author, {**info, "proposal": version}, vocabulary=version) \
                is not None
    summary.update(version=version, stored=stored, unchanged=len(results) - stored)
    return summary
