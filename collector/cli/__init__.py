"""The `msbot` command line: a thin layer of argument parsing over the format, the recorder and the interchange
formats."""
from .app import build_parser, main  # noqa: F401
from .parsing import subgroup  # noqa: F401
