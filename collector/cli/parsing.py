"""What every package's subcommands share: one-line usage errors, groups that several packages fill (`msbot export
lerobot|mcap|rrd`), and KEY=VALUE options."""
from __future__ import annotations

import argparse
import os

from ..errors import UserError


class Parser(argparse.ArgumentParser):
    """Usage errors as one line (and exit code 2), like every other bad input."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


GROUPS: dict[str, argparse._SubParsersAction] = {}


def subgroup(sub, name: str, help: str):
    """The sub-subcommands of a group shared by several packages (e.g. `msbot export lerobot|mcap|rrd`)."""
    if name not in GROUPS:
        p = sub.add_parser(name, help=help)
        GROUPS[name] = p.add_subparsers(dest=f"{name}_format", required=True, metavar="FORMAT")
    return GROUPS[name]


def parse_params(items, flag: str = "--param") -> dict[str, str]:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"{flag} {item!r}: expected KEY=VALUE")
        out[key] = value
    return out


def hardware_arguments(p, title: str, sensors_help: str):
    """The devices of a real setup, as msbot collect and msbot check both take them."""
    hw = p.add_argument_group(title)
    hw.add_argument("--xarm-ip", default=os.environ.get("MSBOT_XARM_IP"), help="the arm's address ($MSBOT_XARM_IP)")
    hw.add_argument("--camera", default=None,
                    help="RealSense serial number or a .bag/.db3 recording (default: the only camera connected)")
    hw.add_argument("--tactile-device", default="0", help="GelSight Mini: video device index or path (default 0)")
    hw.add_argument("--mic-device", default=None, help="microphone: sounddevice name or index (default: system)")
    hw.add_argument("--sensors", default=None, metavar="LIST", help=sensors_help)
