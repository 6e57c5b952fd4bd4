"""A pseudo-terminal driver for `msbot collect --teleop keyboard`: the recorder sees a real terminal."""
import os
import pty
import resource
import select
import signal
import sys
import time
from pathlib import Path

import pytest

MSBOT = str(Path(sys.executable).with_name("msbot"))
RIGHT, LEFT, DOWN, UP = b"\x1b[C", b"\x1b[D", b"\x1b[B", b"\x1b[A"


class Terminal:
    def __init__(self, *args, fsize: int | None = None):
        self.pid, self.fd = pty.fork()
        if self.pid == 0:   # child: become msbot on the pty
            if fsize is not None:
                resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
            os.environ["COLUMNS"] = "160"
            os.execv(MSBOT, [MSBOT, "collect", *map(str, args)])
        self.out = b""
        self.mark = 0        # where the output stood when the last key was sent: what came before answers older keys
        self.status = None

    def pump(self, seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            r, _, _ = select.select([self.fd], [], [], 0.01)
            if r:
                try:
                    self.out += os.read(self.fd, 1 << 16)
                except OSError:
                    return

    def wait_for(self, text: bytes, timeout: float = 30.0):
        """Wait until `text` appears in what was printed since the last key was sent."""
        end = time.monotonic() + timeout
        while text not in self.out[self.mark:]:
            assert time.monotonic() < end, f"never saw {text!r}; output tail: {self.out[-1500:]!r}"
            self.pump(0.05)

    def send(self, data: bytes, then: float = 0.3):
        self.mark = len(self.out)
        os.write(self.fd, data)
        self.pump(then)

    def hold(self, key: bytes, seconds: float):
        """A held key as a terminal's auto-repeat delivers it: the sequence ~30 times a second."""
        end = time.monotonic() + seconds
        self.mark = len(self.out)
        while time.monotonic() < end:
            os.write(self.fd, key)
            self.pump(1 / 30)

    def start_take(self):
        self.wait_for(b"ready")
        self.send(b"\r", then=0.1)
        self.wait_for(b"REC")

    def wait(self, timeout: float = 30.0) -> int:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump(0.05)
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.pump(0.1)
                self.status = os.waitstatus_to_exitcode(status)
                return self.status
        os.kill(self.pid, signal.SIGKILL)
        raise AssertionError(f"msbot did not exit; output tail: {self.out[-1500:]!r}")

    def kill(self):
        if self.status is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
        os.close(self.fd)


@pytest.fixture
def terminal():
    opened = []

    def spawn(*args, **kw):
        t = Terminal(*args, **kw)
        opened.append(t)
        return t
    yield spawn
    for t in opened:
        t.kill()
