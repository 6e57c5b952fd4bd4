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


ARM_SPEC = "tests/data/specs/so101_pick.toml"


def _arm_spec():
    """The SO-101 spec with a depth camera and a wrench sensor besides its two cameras: a robot of any shape."""
    from pathlib import Path

    from collector import parse_task
    text = Path(ARM_SPEC).read_text().replace('modalities = ["front", "wrist"]',
                                              'modalities = ["front", "wrist", "gripper_depth", "wrench"]')
    text += ('\n[sensors.gripper_depth]\nkind = "depth"\n\n[sensors.wrench]\nkind = "vector"\n'
             'names = ["fx", "fy", "fz"]\nunits = "N"\n')
    return parse_task(text, "so101_depth_wrench.toml")


@pytest.fixture(scope="session")
def arm_spec():
    return _arm_spec()


@pytest.fixture(scope="session")
def arm_ds(tmp_path_factory):
    """Three episodes of a joint-space arm (continuous action and state vectors, cameras by their own names), rule
    labels on each; every other one in the default encodings."""
    import numpy as np
    spec = _arm_spec()
    ds = Dataset(tmp_path_factory.mktemp("arm") / "ds", create=True)
    rng = np.random.default_rng(0)
    for j, n in enumerate([30, 36, 24]):
        actions = np.cumsum(rng.normal(0, 2, (n, 6)), axis=0)
        encodings = {"front": "h264", "wrist": "h264:crf=30", "gripper_depth": "delta"} if j % 2 else None
        row = make_episode(ds, spec, actions, states=actions - 1.5, episode_id=f"arm-{j:02d}", seed=j,
                           size=(32, 24), encodings=encodings)
        ds.catalog.add_revision(row.id, rule_like(n, spec.num_stages, shift=1), "rule", "rules")
    ds.close()
    return ds.root
