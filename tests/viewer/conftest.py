"""Small real datasets for the viewer tests: two pouring episodes (truth + rule labels, one with a model analysis)
and one peg-insertion episode (RGB, depth, tactile); a joint-space arm's dataset (continuous action and state)."""
import numpy as np
import pytest

from collector import Dataset, load_task
from collector.format.analysis import write_analysis
from collector.record.synthetic import make_episode
from viewer_testkit import JOINT_STEPS, SO101, joint_moves

N = 60


def staged(n, num_stages, shift=0):
    return [min(num_stages - 1, max(0, (k - shift) * num_stages // n)) for k in range(n)]


@pytest.fixture
def dataset(tmp_path):
    ds = Dataset(tmp_path / "ds", create=True)
    pour = load_task("pouring")
    ids = [a.id for a in pour.actions]
    for j in range(2):
        actions = [ids[(k // 6 + j) % len(ids)] for k in range(N)]
        row = make_episode(ds, pour, actions, truth=staged(N, pour.num_stages), episode_id=f"pour-{j}", seed=j,
                           params={"target_mass_g": "60"} if j else None)
        ds.catalog.add_revision(row.id, staged(N, pour.num_stages, shift=3), "rule", "rules")
    rng = np.random.default_rng(0)
    write_analysis(ds.root, "pour-0", np.arange(N), pour.modalities, rng.dirichlet([1, 1, 1], N), pour.stages,
                   np.eye(pour.num_stages)[staged(N, pour.num_stages)], model="test-model")
    peg = load_task("peg_insertion")
    make_episode(ds, peg, [a.id for a in peg.actions] * 5, truth=staged(35, peg.num_stages), episode_id="peg-0")
    ds.close()
    return tmp_path / "ds"


@pytest.fixture
def viewer(dataset):
    from viewer.app import Viewer, ViewerConfig
    v = Viewer(dataset, ViewerConfig(host="127.0.0.1", port=0, annotator="alice"))
    yield v
    v.stop()


@pytest.fixture
def joint_dataset(tmp_path):
    """A joint-space arm's dataset (continuous action and state, cameras front and wrist): so101-0 with its front
    camera in AV1 as imported (passed through), so101-1 without its wrist camera (an import that skipped it)."""
    ds = Dataset(tmp_path / "joints", create=True)
    spec = load_task(SO101)
    moves = joint_moves()
    for j, extra in enumerate(({"encodings": {"front": "av1"}}, {"leave_out": ("wrist",)})):
        row = make_episode(ds, spec, moves + j, episode_id=f"so101-{j}", seed=j, **extra)
        ds.catalog.add_revision(row.id, staged(JOINT_STEPS, spec.num_stages, shift=4), "llm", "test-llm")
    ds.close()
    return tmp_path / "joints"


@pytest.fixture
def joint_viewer(joint_dataset):
    from viewer.app import Viewer, ViewerConfig
    v = Viewer(joint_dataset, ViewerConfig(host="127.0.0.1", port=0, annotator="alice"))
    yield v
    v.stop()
