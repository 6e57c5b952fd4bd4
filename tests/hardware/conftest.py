"""Fixtures for the hardware backends driven through their vendors' real SDKs, with no device attached."""
import itertools
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent.parent / "collector_record"))   # record_testkit: the pty driver
_hosts = itertools.count(10 + os.getpid() % 200)


@pytest.fixture
def fake_xarm():
    """Start fake controllers, each on a loopback address of its own (the SDK always connects to port 502)."""
    pytest.importorskip("xarm")
    from collector.record.devices.xarm_fake import FakeXArm
    started = []

    def start(**kw):
        host = f"127.0.{next(_hosts) % 250}.{1 + len(started)}"
        try:
            fake = FakeXArm(host, **kw)
        except PermissionError as e:
            pytest.skip(str(e))
        started.append(fake)
        return fake
    yield start
    for f in started:
        f.close()
