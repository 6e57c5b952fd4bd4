"""Task specs, the append-only catalog, and the package layout rules."""
import ast
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from collector import Dataset, StaleRevision, load_task, parse_task
from collector.errors import CatalogError, SpecError
from collector.record.synthetic import make_episode

ROOT = Path(__file__).resolve().parents[2]
MSBOT = [sys.executable, "-m", "collector.cli"]


def run_msbot(*args):
    return subprocess.run([*MSBOT, *map(str, args)], capture_output=True, text=True, timeout=120)


# ---------------------------------------------------------------- specs

def test_shipped_specs_describe_the_paper_tasks():
    pour, peg = load_task("pouring"), load_task("peg_insertion")
    assert pour.stages == ("aligning", "start_pouring", "holding_still", "end_pouring")
    assert pour.modalities == ("rgb", "audio", "tactile") and peg.modalities == ("rgb", "depth", "tactile")
    assert [a.name for a in peg.actions] == ["x-", "x+", "y-", "y+", "z-", "phi+", "hold"]
    assert pour.parameters["initial_mass_g"].values == (90, 120)
    assert pour.parameters["target_mass_g"].values == (40, 60) and pour.parameters["target_mass_g"].condition
    assert {k: v.key for k, v in pour.key_map().items()} == {"left": "left", "right": "right", "down": "down", "up": "up"}
    assert pour.action("phi-").key == "down" and pour.action("phi+").key == "up"    # as in the real setup
    code = peg.rule_set("code").boundaries[1]
    assert (code.at, code.actions, code.offset) == ("last", ("phi+",), 1)
    assert pour.rule_set("code").trim_leading_holds == 10
    assert pour.resolve_params({"target_mass_g": "60"}) == {"initial_mass_g": 90, "target_mass_g": 60}
    assert pour.action_for_signs([0, 0, 0, -1]).name == "phi-"
    assert peg.fixed_cameras == ("depth",) and pour.fixed_cameras == ("tactile",)
    assert peg.frames == 1 and pour.frames is None          # None: the paper's brief history of 6


BASE = (ROOT / "collector/tasks/peg_insertion.toml").read_text()


@pytest.mark.parametrize("edit, field", [
    (lambda s: s.replace('key = "e"', 'key = "q"'), "actions[5].key"),          # clashes with stop
    (lambda s: s.replace('key = "e"', 'key = "left"'), "actions[5].key"),       # bound twice
    (lambda s: s.replace('modalities = ["rgb", "depth", "tactile"]', 'modalities = ["rgb", "smell"]'), "modalities[1]"),
    (lambda s: s.replace('enters = "rotating", at = "first", actions = ["phi+"] },\n  { enters = "second',
                         'enters = "rotating", at = "first", actions = ["spin"] },\n  { enters = "second', 1),
     "rules.paper.boundaries[0].actions"),
    (lambda s: s.replace("dz_mm = -0.75", 'dz_mm = "down"'), "actions[4].step.dz_mm"),
    (lambda s: s.replace('control_hz = 5', 'control_hz = "fast"'), "control_hz"),
    (lambda s: s.replace('name = "peg_insertion"\n', ''), "name"),
    (lambda s: s + "\n[parameters.speed]\nvalues = [1, 2]\ndefault = 3\n", "parameters.speed.default"),
    (lambda s: s.replace('fixed_cameras = ["depth"]', 'fixed_cameras = ["depth", "audio"]'), "fixed_cameras[1]"),
    (lambda s: s.replace('frames = 1', 'frames = 0'), "frames"),
    (lambda s: s.replace('frames = 1', 'frames = "one"'), "frames"),
])
def test_bad_spec_names_file_and_field(tmp_path, edit, field):
    path = tmp_path / "broken.toml"
    path.write_text(edit(BASE))
    with pytest.raises(SpecError) as e:
        load_task(path)
    assert str(path) in str(e.value) and f"'{field}'" in str(e.value)
    r = run_msbot("tasks", path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and field in r.stderr


def test_invalid_toml_and_unknown_task(tmp_path):
    (tmp_path / "x.toml").write_text("name = [")
    r = run_msbot("tasks", tmp_path / "x.toml")
    assert r.returncode == 2 and "not valid TOML" in r.stderr
    r = run_msbot("collect", tmp_path / "ds", "--task", "juggling")
    assert r.returncode == 2 and "unknown task 'juggling'" in r.stderr


def test_a_third_task_is_only_a_spec_file(tmp_path):
    """A new task: a spec file, then datasets, catalog and episodes work with no code change."""
    spec = parse_task("""
name = "wiping"
control_hz = 5
modalities = ["rgb", "tactile"]
stages = ["approach", "wipe"]
description = "Wipe a table."
[[actions]]
name = "z-"
key = "s"
step = { dz_mm = -1 }
[[actions]]
name = "x+"
key = "d"
step = { dx_mm = 1 }
[[actions]]
name = "hold"
[rules.paper]
boundaries = [{ enters = "wipe", at = "first", actions = ["x+"] }]
""", "wiping.toml")
    with Dataset(tmp_path / "ds", create=True) as ds:
        row = make_episode(ds, spec, [0, 0, 2, 1, 1, 1], truth=[0, 0, 0, 1, 1, 1])
        assert row.task == "wiping" and row.num_stages == 2
        with ds.open(row.id) as ep:
            assert ep.spec.stages == ("approach", "wipe") and list(ep.actions()) == [0, 0, 2, 1, 1, 1]


# ---------------------------------------------------------------- catalog

@pytest.fixture
def dataset(tmp_path):
    ds = Dataset(tmp_path / "ds", create=True)
    spec = load_task("peg_insertion")
    row = make_episode(ds, spec, [0] * 4 + [5] * 3 + [4] * 3, truth=[0] * 4 + [1] * 3 + [2] * 3)
    yield ds, row
    ds.close()


def test_revisions_are_append_only(dataset):
    ds, row = dataset
    rule = ds.catalog.add_revision(row.id, [0] * 4 + [1] * 3 + [2] * 3, "rule", "rules:paper")
    ds.catalog.review(row.id, "accepted", "ana")
    db = sqlite3.connect(ds.catalog.path)
    for sql in ("UPDATE revisions SET labels='[]'", "DELETE FROM revisions", "UPDATE episodes SET task='x'",
                "DELETE FROM reviews"):
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            db.execute(sql)
    db.close()
    assert ds.catalog.revisions(row.id, "rule")[0].labels == rule.labels
    assert ds.catalog.current(row.id).source == "rule"          # rule preferred over truth
    human = ds.catalog.add_revision(row.id, [0] * 5 + [1] * 2 + [2] * 3, "human", "ana", parent_id=rule.id,
                                    expect_newest=True)
    assert ds.catalog.current(row.id).id == human.id and human.parent_id == rule.id
    with pytest.raises(StaleRevision, match="reload"):
        ds.catalog.add_revision(row.id, [0] * 10, "human", "bob", parent_id=rule.id, expect_newest=True)
    assert len(ds.catalog.revisions(row.id)) == 3               # truth, rule, human; the stale save added nothing
    with pytest.raises(CatalogError, match="labels for 10 steps"):
        ds.catalog.add_revision(row.id, [0] * 9, "human", "ana")
    with pytest.raises(CatalogError, match="0..2"):
        ds.catalog.add_revision(row.id, [3] * 10, "human", "ana")


def test_reviews_keep_history(dataset):
    ds, row = dataset
    ds.catalog.review(row.id, "rejected", "ana", "blurry")
    ds.catalog.review(row.id, "accepted", "bob", "fine after all")
    assert ds.catalog.episode(row.id).status == "accepted" and ds.catalog.episode(row.id).note == "fine after all"
    assert [r["status"] for r in ds.catalog.reviews(row.id)] == ["rejected", "accepted"]


def test_lost_catalog_keeps_annotators_work(dataset, tmp_path):
    ds, row = dataset
    root = ds.root
    h1 = ds.catalog.add_revision(row.id, [0] * 6 + [1] * 1 + [2] * 3, "human", "ana")
    ds.catalog.add_revision(row.id, [0] * 4 + [1] * 4 + [2] * 2, "human", "bob", parent_id=h1.id)
    r = run_msbot("catalog", "export-labels", root, tmp_path / "human.json")
    assert r.returncode == 0, r.stderr
    ds.close()
    (root / "catalog.sqlite").unlink()      # the catalog is lost
    for side in ("catalog.sqlite-wal", "catalog.sqlite-shm"):
        (root / side).unlink(missing_ok=True)
    r = run_msbot("catalog", "rebuild", root)
    assert r.returncode == 0 and "2 human revisions restored" in r.stdout, r.stdout + r.stderr
    with Dataset(root) as ds2:
        humans = ds2.catalog.revisions(row.id, "human")
        assert [h.labels for h in humans] == [[0] * 6 + [1] + [2] * 3, [0] * 4 + [1] * 4 + [2] * 2]
        assert [h.author for h in humans] == ["ana", "bob"]
        assert ds2.catalog.sources(row.id) == ["human", "truth"]
    # importing the export again adds nothing: revisions are never duplicated
    r = run_msbot("catalog", "import-labels", root, tmp_path / "human.json")
    assert r.returncode == 0 and r.stdout.startswith("imported 0")


def test_info_json_for_dataset_and_episode(dataset):
    ds, row = dataset
    ds.catalog.add_revision(row.id, [0] * 4 + [1] * 3 + [2] * 3, "rule", "rules:paper")
    r = run_msbot("info", ds.root, "--json")
    info = json.loads(r.stdout)
    assert info["count"] == 1 and info["unfinished"] == []
    ep = info["episodes"][0]
    assert ep["id"] == row.id and ep["label_sources"] == ["rule", "truth"] and ep["status"] == "unreviewed"
    assert ep["streams"]["rgb"]["count"] > 0 and ep["streams"]["action"]["rate_hz"] == pytest.approx(5, rel=1e-3)
    r = run_msbot("info", ds.root / ep["path"], "--json")
    one = json.loads(r.stdout)
    assert one["task"] == "peg_insertion" and set(one["streams"]) >= {"rgb", "depth", "tactile", "pose", "action"}


# ---------------------------------------------------------------- layout

ALLOWED = {"sim": set(), "collector": {"sim"}, "labeler": {"collector"}, "trainer": {"collector"},
           "viewer": {"collector", "labeler", "trainer"}}


def test_imports_run_one_way():
    for pkg, allowed in ALLOWED.items():
        for f in (ROOT / pkg).rglob("*.py"):
            tree = ast.parse(f.read_text())
            for node in ast.walk(tree):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
                for n in names:
                    top = n.split(".")[0]
                    if top in ALLOWED and top != pkg:
                        assert top in allowed, f"{f.relative_to(ROOT)} imports {n}: {pkg} may import only {allowed}"


def test_help_lists_subcommands():
    r = run_msbot("--help")
    assert r.returncode == 0
    for cmd in ("collect", "info", "recover", "catalog", "review", "tasks"):
        assert cmd in r.stdout


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of ours it imports, at any depth in the file (function-level imports included).
    `from pkg import name` counts as importing the module pkg.name where that is a module, else pkg itself; the
    implicit run of a parent package's __init__ is not an edge (a package face only hands names on)."""
    files = {}
    for pkg in ALLOWED:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            files[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    graph = {}
    for mod, (f, is_pkg) in files.items():
        here = mod.split(".") if is_pkg else mod.split(".")[:-1]
        edges = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = here[:len(here) - node.level + 1] if node.level else []
                base = ".".join(base + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            edges |= {t for t in targets if t in files and t != mod}
        graph[mod] = edges
    return graph


def test_no_import_cycles():
    graph = import_graph()
    assert "collector.format.episode" in graph and "collector.version" in graph["collector.format.episode"]
    # Tarjan's strongly connected components: any with more than one module is a cycle
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"
