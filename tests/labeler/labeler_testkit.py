"""Shared test data for the labeler: hand-built action sequences written as real episodes."""
import pytest

from collector import Dataset, load_task
from collector.record.synthetic import make_episode


def ids(spec, names):
    return [spec.action(n).id for n in names]


def seq(*parts):
    """seq(("hold", 3), ("x+", 5), ...) -> a flat list of action names."""
    return [name for name, count in parts for _ in range(count)]


POURING = seq(("hold", 3), ("x+", 5), ("hold", 2), ("x-", 1), ("phi-", 6), ("hold", 8), ("phi-", 1), ("hold", 3),
              ("phi+", 4), ("hold", 2))
POURING_TRUTH = [0] * 11 + [1] * 6 + [2] * 12 + [3] * 6
PEG = seq(("x+", 4), ("y-", 3), ("z-", 6), ("phi+", 5), ("hold", 1), ("phi+", 2), ("z-", 7), ("hold", 1))
PEG_TRUTH = [0] * 13 + [1] * 8 + [2] * 8
# simulator settings for recorded demonstrations whose labels come from the actions: small sensors at the control
# rate, so recording costs little beyond the physics
SIM_SMALL = {"sensors": {"rgb_size": (80, 60), "depth_size": (80, 60), "tactile_size": (80, 60), "audio_hz": 8000,
                         "rgb_hz": 5.0, "depth_hz": 5.0, "tactile_hz": 5.0}}


def record_sim_takes(ds, tasks=("pouring", "peg_insertion"), seed=1):
    """One scripted simulator take of each task into ds, at SIM_SMALL's sizes (needs the sim package)."""
    from collector.record.scripted import record_scripted
    for task in tasks:
        spec = load_task(task)
        record_scripted(ds, spec, spec.resolve_params({}), seed=seed, sim_params=SIM_SMALL)


@pytest.fixture
def pouring():
    return load_task("pouring")


@pytest.fixture
def peg():
    return load_task("peg_insertion")


@pytest.fixture
def dataset(tmp_path, pouring):
    """Three pouring episodes (different timing) with truth, the first with leading holds."""
    ds = Dataset(tmp_path / "ds", create=True)
    variants = [POURING, seq(("x-", 4), ("phi-", 3), ("hold", 5), ("phi+", 3)),
                seq(("hold", 1), ("x+", 2), ("phi-", 4), ("hold", 9), ("phi+", 2), ("hold", 1))]
    truths = [POURING_TRUTH, [0] * 4 + [1] * 3 + [2] * 5 + [3] * 3, [0] * 3 + [1] * 4 + [2] * 9 + [3] * 3]
    for k, (names, truth) in enumerate(zip(variants, truths)):
        make_episode(ds, pouring, ids(pouring, names), truth=truth, episode_id=f"pour-{k}", seed=k,
                     rates={"rgb": 10.0, "tactile": 5.0, "audio": 10.0}, size=(32, 24))
    yield ds
    ds.close()
