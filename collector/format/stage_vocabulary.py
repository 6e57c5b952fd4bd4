"""Each task's stage vocabulary in a dataset: its stage names in order, versioned. A change appends a version; no
version is ever edited, so no label revision ever changes its meaning.

Version 0 of a task is the stages of the spec stored in its episode files. A rename appends a version whose map is the
identity; a merge of adjacent stages one whose map sends them to one stage (stage k of the version before is stage
map[k] of the new one: non-decreasing, onto, so the order of the stages is kept); a proposal (`msbot stages propose`:
new stages from an LLM) one with no map, as its stages are not the old ones renamed.

Every label revision records the version it was written under (catalog `revisions.vocabulary`), so it always reads
back with its own names. The current views (the viewer, `msbot label eval`, exports, training sets) read it in the
newest version through the maps, and leave out a revision that a version without a map stands between: its stages are
not the current ones, and nothing reinterprets them. Versions are catalog writes like any other (journal op
"vocabulary", one line each), so `msbot catalog rebuild` restores them, and a write killed at any point leaves the old
version or the new one.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from ..errors import UserError

NAME = re.compile(r"^\w(?:[\w .+\-]{0,38}[\w.+\-])?$")   # 1-40 characters: letters, digits, _ . + - and inner spaces
OPS = ("spec", "rename", "merge", "propose", "import")


@dataclass(frozen=True)
class StageVocabulary:
    task: str
    version: int
    stages: tuple[str, ...]
    mapping: tuple[int, ...] | None = None   # stage k of version-1 is stage mapping[k] of this one; None: no map
    change: str = "spec"                      # spec (version 0), rename, merge, propose, import
    author: str = ""
    created_at: str = ""
    info: dict = field(default_factory=dict)

    @property
    def size(self) -> int:
        return len(self.stages)

    def index(self, name: str) -> int:
        if name not in self.stages:
            raise UserError(f"task {self.task}: no stage {name!r} (stages: {', '.join(self.stages)})")
        return self.stages.index(name)


def check_names(stages, where: str = "stages") -> tuple[str, ...]:
    """Stage names as a vocabulary holds them: each 1-40 letters, digits, _ . + - or inner spaces; none twice."""
    out = tuple(stages)
    if not out:
        raise UserError(f"{where}: no stage names")
    for s in out:
        if not isinstance(s, str) or not NAME.match(s):
            raise UserError(f"{where}: {s!r} is not a stage name (1-40 letters, digits, _ . + - or inner spaces)")
    dup = next((s for s in out if out.count(s) > 1), None)
    if dup is not None:
        raise UserError(f"{where}: stage {dup!r} is named twice")
    return out


def check_mapping(mapping, before: int, after: int, where: str = "mapping") -> tuple[int, ...]:
    """A map from `before` stages onto `after` that keeps their order: starts at 0, each step 0 or +1, ends at
    after-1."""
    m = tuple(int(x) for x in mapping)
    ok = len(m) == before and before > 0 and m[0] == 0 and m[-1] == after - 1 and \
        all(b - a in (0, 1) for a, b in zip(m, m[1:]))
    if not ok:
        raise UserError(f"{where}: {list(m)} does not map {before} stages onto {after} in order")
    return m


def renamed(v: StageVocabulary, old: str, new: str) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """The stages and map of renaming stage `old` to `new`."""
    k = v.index(old)
    if new == old:
        raise UserError(f"task {v.task}: stage {old!r} already has that name")
    if new in v.stages:
        raise UserError(f"task {v.task}: there is a stage {new!r} already; merge the two stages instead "
                        f"(msbot stages merge DATASET {old} {new} --into {new}) if they are adjacent")
    stages = v.stages[:k] + (new,) + v.stages[k + 1:]
    return check_names(stages, f"new name {new!r}"), tuple(range(v.size))


def merged(v: StageVocabulary, names, into: str) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """The stages and map of merging the named stages, which must be adjacent, into one stage named `into`."""
    names = list(dict.fromkeys(names))
    if len(names) < 2:
        raise UserError(f"task {v.task}: merging needs two or more different stages (got {', '.join(names) or 'none'})")
    ks = sorted(v.index(n) for n in names)
    if ks != list(range(ks[0], ks[0] + len(ks))):
        between = [v.stages[j] for j in range(ks[0], ks[-1] + 1) if j not in ks]
        raise UserError(f"task {v.task}: stages {', '.join(names)} are not adjacent ({', '.join(between)} lies "
                        f"between them: merging them would break the stages' order)")
    lo, hi = ks[0], ks[-1]
    if into in v.stages and into not in names:
        raise UserError(f"task {v.task}: --into {into!r} is the name of another stage")
    stages = v.stages[:lo] + (into,) + v.stages[hi + 1:]
    mapping = tuple(k if k < lo else lo if k <= hi else k - (hi - lo) for k in range(v.size))
    return check_names(stages, f"--into {into!r}"), mapping


def stage_map(chain: dict[int, StageVocabulary], a: int, b: int) -> np.ndarray | None:
    """Version a's stage indices in version b's, or None where no chain of maps keeps their meaning: forward through
    every map from a to b; backward only through renames (a merge cannot be undone, a proposal has no map)."""
    if a not in chain or b not in chain:
        return None
    m = np.arange(chain[a].size)
    if a <= b:
        for v in range(a + 1, b + 1):
            if chain[v].mapping is None:
                return None
            m = np.asarray(chain[v].mapping)[m]
        return m
    for v in range(a, b, -1):
        mp = chain[v].mapping
        if mp is None or len(set(mp)) != len(mp) or chain[v - 1].size != chain[v].size:
            return None
        m = np.argsort(np.asarray(mp))[m]
    return m


def readable_from(chain: dict[int, StageVocabulary]) -> int:
    """The oldest version whose labels read in the newest one: the newest version without a map (0 at least)."""
    return max([v for v, voc in chain.items() if voc.mapping is None], default=0)


def renames_only(chain: dict[int, StageVocabulary], newest: int) -> bool:
    """Whether every version after 0 up to `newest` only renamed stages (a stage's meaning, and a rule set's search
    for it, unchanged)."""
    return all(chain[v].mapping is not None and list(chain[v].mapping) == list(range(chain[v].size))
               for v in range(1, newest + 1))


def restaged(spec, chain: dict[int, StageVocabulary]):
    """The spec with the newest version's stage names: what a training set built now stores. Its rule sets are kept
    through renames (their `enters` renamed); after a merge or a proposal they no longer fit and are left out (a
    merged rule's search for the next boundary would start at another step)."""
    import tomllib

    from .spec import parse_task, toml_document
    if not chain:
        return spec
    newest = max(chain)
    v = chain[newest]
    doc = tomllib.loads(spec.source)
    old = list(doc.get("stages", []))
    doc["stages"] = list(v.stages)
    if renames_only(chain, newest) and len(old) == v.size:
        names = dict(zip(chain[0].stages if 0 in chain else old, v.stages))
        for rs in (doc.get("rules") or {}).values():
            for b in rs.get("boundaries", []):
                b["enters"] = names.get(b.get("enters"), b.get("enters"))
    else:
        doc.pop("rules", None)
        doc.pop("default_rules", None)
    text = (f"# {spec.name}'s spec with the stages of the dataset's stage vocabulary version {newest} "
            f"({v.change})\n" + toml_document(doc))
    return parse_task(text, f"{spec.path} (stage vocabulary version {newest})")
