"""Fixtures for these tests; the helpers live in labeler_testkit.py (a unique name, so test modules can import them
whatever order pytest loads the conftest files in)."""
from labeler_testkit import *  # noqa: F401,F403
