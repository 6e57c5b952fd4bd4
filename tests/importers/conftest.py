"""`msbot` run in process, for the importer tests (the bags they read are made by bag_testkit)."""
import pytest


@pytest.fixture
def msbot():
    from collector.cli import main

    def run(*argv) -> int:
        return main([str(a) for a in argv])
    return run
