"""The collector owns what a dataset is and how one is made.

Layout, bottom up: errors, progress and version (shared by every package); format/ (what a dataset is: task specs,
the MCAP episode format, the SQLite catalog); record/ (recording: the threaded recorder, keyboard and scripted
teleoperation, the simulator, synthetic and hardware devices); interchange/ (formats in and out: MCAP copies,
LeRobot); cli/ (the `msbot` command, a thin layer over the rest). The names below are the format's public face.
"""
from .version import __version__  # noqa: F401

from .errors import UserError, SpecError, EpisodeError, CatalogError, StaleRevision  # noqa: E402,F401
from .format.spec import TaskSpec, Action, load_task, parse_task, available_tasks  # noqa: E402,F401
from .format.episode import Episode, EpisodeWriter, Sample, recover  # noqa: E402,F401
from .format.catalog import Catalog, Revision, SOURCES, DEFAULT_PREFERENCE  # noqa: E402,F401
from .format.dataset import Dataset, Selected  # noqa: E402,F401
from .format.steps import ControlSteps  # noqa: E402,F401
