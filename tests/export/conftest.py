"""Small real datasets for the export tests, and `msbot` run in process."""
import pytest

from collector import Dataset, load_task
from collector.format.codecs import DEFAULTS
from collector.record.synthetic import make_episode


def rule_like(n, num_stages, shift=0):
    """Stages of roughly equal length in order (what a rule labeller gives), moved by `shift` steps."""
    return [min(num_stages - 1, max(0, (k - shift) * num_stages // n)) for k in range(n)]


def _build(root, task, lengths, params=None):
    spec = load_task(task)
    ds = Dataset(root, create=True)
    ids = [a.id for a in spec.actions]
    rows = []
    for j, n in enumerate(lengths):
        actions = [ids[(k // 3 + j) % len(ids)] for k in range(n)]
        # every other episode in the default encodings (h264, depth in steps), the rest as before 0.2 (JPEG, raw):
        # the exports read both
        row = make_episode(ds, spec, actions, truth=rule_like(n, spec.num_stages), params=params,
                           episode_id=f"{task}-{j:02d}", seed=j, encodings=DEFAULTS if j % 2 else None)
        ds.catalog.add_revision(row.id, rule_like(n, spec.num_stages, shift=2), "rule", "rules")
        rows.append(row)
    return ds, spec, rows


@pytest.fixture(scope="session")
def pouring_ds(tmp_path_factory):
    """Four pouring episodes: rule labels on all, a human revision on one, one episode rejected."""
    ds, spec, rows = _build(tmp_path_factory.mktemp("pour") / "ds", "pouring", [20, 30, 25, 22])
    ds.catalog.add_revision(rows[1].id, rule_like(30, spec.num_stages, shift=-3), "human", "ann")
    ds.catalog.review(rows[3].id, "rejected", "ann", "blurry")
    ds.catalog.review(rows[0].id, "accepted", "ann")
    ds.catalog.review(rows[2].id, "accepted", "ann")
    ds.close()
    return ds.root


@pytest.fixture(scope="session")
def peg_ds(tmp_path_factory):
    ds, _, _ = _build(tmp_path_factory.mktemp("peg") / "ds", "peg_insertion", [20, 24])
    ds.close()
    return ds.root


@pytest.fixture(scope="session")
def msbot():
    return run_msbot


def run_msbot(argv) -> int:
    from collector.cli import main
    return main([str(a) for a in argv])
