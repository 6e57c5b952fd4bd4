"""Fixtures for these tests; the helpers live in record_testkit.py (a unique name, so test modules can import them
whatever order pytest loads the conftest files in)."""
from record_testkit import *  # noqa: F401,F403
