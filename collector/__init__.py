"""The collector owns what a dataset is: task specs, the MCAP episode format, the SQLite catalog, and the recorder."""
__version__ = "0.1.0"

from .errors import UserError, SpecError, EpisodeError, CatalogError, StaleRevision  # noqa: E402,F401
from .format.spec import TaskSpec, Action, load_task, parse_task, available_tasks  # noqa: E402,F401
from .format.episode import Episode, EpisodeWriter, Sample, recover  # noqa: E402,F401
from .format.catalog import Catalog, Revision, SOURCES, DEFAULT_PREFERENCE  # noqa: E402,F401
from .format.dataset import Dataset, Selected  # noqa: E402,F401
